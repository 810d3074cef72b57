"""``write_ply``: a binary little-endian PLY point cloud (x y z float32, red green blue uint8, confidence).

    ply
    format binary_little_endian 1.0
    element vertex P
    property float x / y / z
    property uchar red / green / blue
    property float confidence
    end_header
    P packed 19-byte records

Written with one numpy structured array (no padding: the dtype's fields are packed). Write it inside an
``atomic_dir`` (as the CLI does) so that a reader never sees a half-written file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from jaxtyping import Float, UInt8

PLY_DTYPE = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("confidence", "<f4"),
    ]
)
_PLY_TYPES = {"<f4": "float", "u1": "uchar"}


def write_ply(
    path: str | Path,
    xyz: Float[np.ndarray, "P 3"],
    rgb: UInt8[np.ndarray, "P 3"],
    confidence: Float[np.ndarray, " P"],
) -> Path:
    """Write the points to ``path`` (binary little-endian PLY, see the module docstring)."""
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    rgb = np.asarray(rgb).reshape(-1, 3)
    confidence = np.asarray(confidence, np.float32).reshape(-1)
    if rgb.dtype != np.uint8:
        raise ValueError(f"rgb: got dtype {rgb.dtype}, need uint8")
    if not len(xyz) == len(rgb) == len(confidence):
        raise ValueError(f"xyz, rgb, confidence: got {len(xyz)}, {len(rgb)}, {len(confidence)} points")
    vertices = np.empty(len(xyz), PLY_DTYPE)
    for i, c in enumerate("xyz"):
        vertices[c] = xyz[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        vertices[c] = rgb[:, i]
    vertices["confidence"] = confidence
    props = "".join(
        f"property {_PLY_TYPES[PLY_DTYPE[n].str.replace('|', '')]} {n}\n" for n in PLY_DTYPE.names
    )
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\n{props}end_header\n"
    path = Path(path)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())
    return path
