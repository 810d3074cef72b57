"""A triangle mesh of the keyframe depth maps: Open3D's TSDF integration (``t.geometry.VoxelBlockGrid``;
the legacy ``ScalableTSDFVolume`` of the open3d-cpu 0.20 wheel extracts no surface here).

Each keyframe's depth map, with the pixels below the confidence threshold removed (confidence =
1 / (1 + std / depth), see ``fusion_jax._reconstruct``), is integrated into one truncated signed
distance volume with its keyframe colour; marching cubes then gives the coloured mesh. Open3D's
integration weighs every integrated pixel 1: the confidence enters as the threshold, not as a weight.

The voxel size defaults to the scene's scale, ``median kept depth / VOXELS_PER_DEPTH`` (2 cm at 2.5 m),
so a model in arbitrary units (COLMAP) gets a mesh of the same resolution as one in metres; the
truncation distance is ``TRUNCATION_VOXELS`` voxels.
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .._camera import Intrinsics
from ._frame import DataError

VOXELS_PER_DEPTH = 128
TRUNCATION_VOXELS = 4
BLOCK_COUNT = 40000  # hash-map capacity in 16^3-voxel blocks (Open3D grows it when needed)


def _open3d():
    """Open3D; its CPU wheel links libusb-1.0 (for Azure Kinect support), which a bare machine lacks:
    the PyPI package ``libusb-package`` ships that library, loaded first so Open3D's import finds it."""
    try:
        import open3d as o3d

        return o3d
    except ImportError:
        pass
    try:
        import libusb_package

        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
        import open3d as o3d
    except (ImportError, OSError) as e:
        raise DataError(f"the mesh needs Open3D (pip install open3d-cpu libusb-package): {e}") from None
    return o3d


def default_voxel_size(depths: Sequence[np.ndarray], masks: Sequence[np.ndarray]) -> float:
    kept = np.concatenate([d[m] for d, m in zip(depths, masks, strict=True)]) if depths else np.zeros(0)
    if kept.size == 0:
        raise DataError("no keyframe pixel passes the mesh's confidence threshold: no mesh")
    return float(np.median(kept)) / VOXELS_PER_DEPTH


def tsdf_mesh(
    depths: Sequence[np.ndarray],
    colours: Sequence[np.ndarray],
    masks: Sequence[np.ndarray],
    poses: Sequence[np.ndarray],
    intrinsics: Sequence[Intrinsics],
    *,
    voxel_size: float | None = None,
    max_depth: float,
):
    """(vertices (V, 3) float64, triangles (T, 3) int32, vertex colours (V, 3) float64 in [0, 1], voxel size)
    of the keyframes' depth maps (metres or model units), each with its mask of pixels to integrate,
    camera-to-world pose and intrinsics."""
    o3d = _open3d()
    o3c = o3d.core
    voxel = default_voxel_size(depths, masks) if voxel_size is None else float(voxel_size)
    if not voxel > 0:
        raise DataError(f"--voxel-size must be positive, got {voxel}")
    device = o3c.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=16,
        block_count=BLOCK_COUNT,
        device=device,
    )
    for depth, colour, mask, pose, k in zip(depths, colours, masks, poses, intrinsics, strict=True):
        if not mask.any():  # Open3D refuses an integration that touches no block
            continue
        d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(np.where(mask, depth, 0.0), np.float32)))
        c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(colour, np.float32)))
        km = o3c.Tensor(np.asarray(k.matrix(), np.float64))
        extrinsic = o3c.Tensor(np.linalg.inv(np.asarray(pose, np.float64)))  # world -> camera
        try:
            blocks = grid.compute_unique_block_coordinates(
                d, km, extrinsic, 1.0, float(max_depth), float(TRUNCATION_VOXELS)
            )
        except RuntimeError as e:  # Open3D samples the depth map sparsely: a few kept pixels touch nothing
            if "No block is touched" not in str(e):
                raise
            continue
        grid.integrate(blocks, d, c, km, km, extrinsic, 1.0, float(max_depth), float(TRUNCATION_VOXELS))
    # A voxel counts once one keyframe observed it (each integration adds weight 1).
    mesh = grid.extract_triangle_mesh(weight_threshold=0.5)
    if mesh.vertex.positions.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3)), voxel
    return (
        mesh.vertex.positions.numpy().astype(np.float64),
        mesh.triangle.indices.numpy().astype(np.int32),
        np.clip(mesh.vertex.colors.numpy().astype(np.float64), 0.0, 1.0),
        voxel,
    )


def write_mesh_ply(path: str | Path, vertices, triangles, colours) -> None:
    """A binary PLY of the mesh (vertices with colour, triangles) through Open3D's writer."""
    o3d = _open3d()
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)),
    )
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colours, np.float64))
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False):
        raise OSError(f"could not write {path}")


def read_mesh_ply(path: str | Path):
    """(vertices, triangles, colours) of a mesh PLY, read with Open3D."""
    o3d = _open3d()
    mesh = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles), np.asarray(mesh.vertex_colors)
