"""A triangle mesh of the keyframe depth maps: a TSDF in Open3D's ``t.geometry.VoxelBlockGrid`` (the
legacy ``ScalableTSDFVolume`` of the open3d-cpu 0.20 wheel extracts no surface here), integrated with a
weight per pixel, then Open3D's marching cubes.

Open3D's own ``VoxelBlockGrid.integrate`` gives every pixel weight 1, so there the confidence could only
be a threshold (an earlier version integrated only the pixels with std / depth <= --max-std: about 5-9 %
of the HoloLens keyframe pixels, a mesh of scattered patches). Here the blocks are activated by Open3D
(``compute_unique_block_coordinates``) and each voxel's running average is updated in NumPy, as Open3D's
"customized integration" does, with the pixel's weight: the inverse relative variance
``(depth / std)^2`` (``inverse_variance_weights``). The TSDF is then the inverse-variance weighted mean of
the keyframes' signed distances, and a voxel's accumulated weight W is the inverse relative variance of
that mean, so the surface is extracted where the fused relative std ``1 / sqrt(W)`` is small enough:
``weight_threshold(min_confidence)``, with confidence = 1 / (1 + std / depth) as for a pixel. (The
keyframes share frames, so their errors are not independent and W overstates the fused certainty.)

The voxel size defaults to the scene's scale, ``median integrated depth / VOXELS_PER_DEPTH`` (2 cm at
2.5 m), so a model in arbitrary units (COLMAP) gets a mesh of the same resolution as one in metres; the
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
BLOCK_RESOLUTION = 16
# The hash map's initial capacity in 16^3-voxel blocks. Open3D grows it when an activation needs more
# (a test checks that the mesh is the same), and allocates every block's voxels up front: 40000 blocks
# were 3.3 GB and 3.3 s of a mesh's time on a 2-core AMD EPYC, 1024 are 84 MB and 0.08 s.
BLOCK_COUNT = 1024
BLOCKS_PER_PASS = 1024  # voxels projected at once: 1024 blocks x 4096 voxels (bounded memory)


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


def inverse_variance_weights(depth: np.ndarray, std: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(depth / std)^2 where ``mask`` (and std > 0), else 0: a pixel's inverse relative variance."""
    ok = mask & (std > 0) & (depth > 0) & np.isfinite(depth) & np.isfinite(std)
    return np.where(ok, (depth / np.where(ok, std, 1.0)) ** 2, 0.0)


def weight_threshold(min_confidence: float) -> float:
    """The accumulated inverse relative variance W at which a voxel's fused confidence
    1 / (1 + 1 / sqrt(W)) reaches ``min_confidence`` (in (0, 1))."""
    if not 0.0 < min_confidence < 1.0:
        raise DataError(f"the mesh's minimum confidence must be in (0, 1), got {min_confidence}")
    return (min_confidence / (1.0 - min_confidence)) ** 2


def default_voxel_size(depths: Sequence[np.ndarray], weights: Sequence[np.ndarray]) -> float:
    kept = np.concatenate([d[w > 0] for d, w in zip(depths, weights, strict=True)]) if depths else []
    if len(kept) == 0:
        raise DataError("no keyframe pixel has a positive mesh weight: no mesh")
    return float(np.median(kept)) / VOXELS_PER_DEPTH


def tsdf_mesh(
    depths: Sequence[np.ndarray],
    colours: Sequence[np.ndarray],
    weights: Sequence[np.ndarray],
    poses: Sequence[np.ndarray],
    intrinsics: Sequence[Intrinsics],
    *,
    min_weight: float,
    voxel_size: float | None = None,
    max_depth: float,
    block_count: int = BLOCK_COUNT,
):
    """(vertices (V, 3) float64, triangles (T, 3) int32, vertex colours (V, 3) float64 in [0, 1], voxel size)
    of the keyframes' depth maps (metres or model units), each with its per-pixel weights (0: not
    integrated; a boolean mask is weight 1), camera-to-world pose and intrinsics; the surface where the
    voxels' accumulated weight is >= ``min_weight``. ``block_count``: the voxel-block hash map's initial
    capacity (it grows as needed)."""
    o3d = _open3d()
    o3c = o3d.core
    weights = [np.asarray(w, np.float64) for w in weights]
    voxel = default_voxel_size(depths, weights) if voxel_size is None else float(voxel_size)
    if not voxel > 0:
        raise DataError(f"--voxel-size must be positive, got {voxel}")
    if not min_weight > 0:
        raise DataError(f"the mesh's weight threshold must be positive, got {min_weight}")
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=BLOCK_RESOLUTION,
        block_count=block_count,
        device=o3c.Device("CPU:0"),
    )
    trunc = TRUNCATION_VOXELS * voxel
    for depth, colour, weight, pose, k in zip(depths, colours, weights, poses, intrinsics, strict=True):
        keep = (weight > 0) & np.isfinite(depth) & (depth > 0) & (depth <= max_depth)
        if not keep.any():  # Open3D refuses an activation that touches no block
            continue
        d = np.ascontiguousarray(np.where(keep, depth, 0.0), np.float32)
        km = np.asarray(k.matrix(), np.float64)
        extrinsic = np.linalg.inv(np.asarray(pose, np.float64))  # world -> camera
        try:
            blocks = grid.compute_unique_block_coordinates(
                o3d.t.geometry.Image(o3c.Tensor(d)),
                o3c.Tensor(km),
                o3c.Tensor(extrinsic),
                1.0,
                float(max_depth),
                float(TRUNCATION_VOXELS),
            )
        except RuntimeError as e:  # Open3D samples the depth map sparsely: a few kept pixels touch nothing
            if "No block is touched" not in str(e):
                raise
            continue
        _integrate(grid, blocks, d, np.where(keep, weight, 0.0), colour, km, extrinsic, trunc)
    mesh = grid.extract_triangle_mesh(weight_threshold=float(min_weight))
    if mesh.vertex.positions.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3)), voxel
    return (
        mesh.vertex.positions.numpy().astype(np.float64),
        mesh.triangle.indices.numpy().astype(np.int32),
        np.clip(mesh.vertex.colors.numpy().astype(np.float64), 0.0, 1.0),
        voxel,
    )


def _integrate(grid, blocks, depth, weight, colour, km, extrinsic, trunc) -> None:
    """One keyframe into the grid: each voxel of the touched blocks projected to its nearest pixel (pixel
    centres at integer coordinates, as ``Intrinsics``; Open3D's kernel truncates, half a pixel off), the
    projective signed distance truncated to [-trunc, trunc] (voxels further behind the surface untouched,
    as Open3D), and tsdf, colour <- weighted running means, weight += the pixel's weight."""
    hashmap = grid.hashmap()
    hashmap.activate(blocks)
    buf, _ = hashmap.find(blocks)
    # Open3D's CPU tensors share memory with these arrays: the updates below write the grid.
    tsdf = grid.attribute("tsdf").numpy().reshape(-1)
    acc = grid.attribute("weight").numpy().reshape(-1)
    col = grid.attribute("color").numpy().reshape(-1, 3)
    h, w = depth.shape
    for start in range(0, buf.shape[0], BLOCKS_PER_PASS):
        coords, index = grid.voxel_coordinates_and_flattened_indices(buf[start : start + BLOCKS_PER_PASS])
        xyz = coords.numpy().astype(np.float64) @ extrinsic[:3, :3].T + extrinsic[:3, 3]
        z = xyz[:, 2]
        front = z > 0
        zs = np.where(front, z, 1.0)
        u = np.rint(km[0, 0] * xyz[:, 0] / zs + km[0, 2])
        v = np.rint(km[1, 1] * xyz[:, 1] / zs + km[1, 2])
        inside = front & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        i = np.nonzero(inside)[0]
        ui, vi = u[i].astype(np.int64), v[i].astype(np.int64)
        sdf = depth[vi, ui] - z[i]
        wi = weight[vi, ui]
        use = (wi > 0) & (sdf >= -trunc)
        i, sdf, wi, ui, vi = i[use], sdf[use], wi[use], ui[use], vi[use]
        j = index.numpy()[i]
        w0 = acc[j].astype(np.float64)
        w1 = w0 + wi
        tsdf[j] = (w0 * tsdf[j] + wi * np.minimum(sdf, trunc) / trunc) / w1
        col[j] = (w0[:, None] * col[j] + wi[:, None] * colour[vi, ui]) / w1[:, None]
        acc[j] = w1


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
