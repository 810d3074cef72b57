"""A 3D view of a reconstruction: a rerun recording (``recording.rrd``; open it with ``rerun
recording.rrd``, the viewer that ``pip install rerun-sdk`` installs).

Entities: ``world/cloud`` (points with colour), ``world/mesh`` (the TSDF mesh), and per keyframe
``world/keyframes/<stem>`` (its camera pose) with ``.../image`` (pinhole camera, colour image),
``.../image/depth`` (depth map) and ``.../uncertainty`` (std map, as an image of its own). The world is
the poses' frame: x right, y down, z forward (RDF).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._camera import Intrinsics


def write_recording(
    path: str | Path,
    keyframes: list[dict],
    cloud: tuple[np.ndarray, np.ndarray],
    mesh: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
) -> None:
    """``keyframes``: dicts of stem, pose (4x4 camera-to-world), intrinsics (``Intrinsics``), image (H, W, 3)
    in [0, 1], depth (H, W), std (H, W); ``cloud``: (xyz, rgb uint8); ``mesh``: (vertices, triangles,
    colours in [0, 1]) or None."""
    import rerun as rr

    rec = rr.RecordingStream("fusion_jax_reconstruction")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    xyz, rgb = cloud
    rec.log("world/cloud", rr.Points3D(xyz, colors=rgb), static=True)
    if mesh is not None and len(mesh[1]):
        vertices, triangles, colours = mesh
        rec.log(
            "world/mesh",
            rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_colors=colours),
            static=True,
        )
    for kf in keyframes:
        base = f"world/keyframes/{rr.escape_entity_path_part(kf['stem'])}"
        pose = np.asarray(kf["pose"], np.float64)
        k: Intrinsics = kf["intrinsics"]
        h, w = kf["depth"].shape
        rec.log(base, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]), static=True)
        rec.log(
            f"{base}/image",
            rr.Pinhole(
                focal_length=[float(k.fx), float(k.fy)],
                principal_point=[float(k.cx), float(k.cy)],
                width=w,
                height=h,
            ),
            static=True,
        )
        image = np.clip(np.round(np.asarray(kf["image"]) * 255), 0, 255).astype(np.uint8)
        rec.log(f"{base}/image", rr.Image(image), static=True)
        rec.log(
            f"{base}/image/depth", rr.DepthImage(np.asarray(kf["depth"], np.float32), meter=1.0), static=True
        )
        rec.log(
            f"{base}/uncertainty", rr.DepthImage(np.asarray(kf["std"], np.float32), meter=1.0), static=True
        )
    rec.flush()
    rec.disconnect()


def read_recording(path: str | Path) -> dict[str, dict[str, int]]:
    """What an .rrd file holds, read back with rerun's own reader: entity path -> {component column
    (e.g. ``Points3D:positions``): the number of values in its first row}."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, int]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        entity = out.setdefault(str(chunk.entity_path), {})
        for name, column in zip(batch.schema.names, batch.columns, strict=True):
            if ":" in name and not name.startswith("rerun.") and len(column):
                first = column[0].values if hasattr(column[0], "values") else None
                entity[name] = len(first) if first is not None else 1
    return out
