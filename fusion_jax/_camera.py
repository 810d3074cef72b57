"""Pinhole camera geometry: intrinsics, back-projection, projection and SE(3) poses (jaxlie).

Conventions: pixel (u, v) has its centre at integer coordinates, u to the right, v down; the camera
frame is x right, y down, z forward (OpenCV). Poses are ``jaxlie.SE3`` camera-to-world transforms
T_wc; the transform taking keyframe points into a reference camera is T_rk = T_wr^-1 T_wk.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import jaxlie
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._checks import check_array, check_rigid, check_unit_quaternion, is_concrete


class Intrinsics(eqx.Module):
    """Pinhole intrinsics fx, fy, cx, cy in pixels (a pytree of four scalars)."""

    fx: Float[Array, ""]
    fy: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]

    def __init__(self, fx, fy, cx, cy):
        vals = [jnp.asarray(v, dtype=jnp.float32) for v in (fx, fy, cx, cy)]
        for name, v in zip(("fx", "fy", "cx", "cy"), vals, strict=True):
            if v.shape != ():
                raise ValueError(f"Intrinsics.{name} must be a scalar, got shape {v.shape}")
            if is_concrete(v) and not bool(jnp.isfinite(v)):
                raise ValueError(f"Intrinsics.{name} must be finite, got {float(v)}")
            if name in ("fx", "fy") and is_concrete(v) and not float(v) > 0:
                raise ValueError(f"Intrinsics.{name} must be > 0, got {float(v)}")
        self.fx, self.fy, self.cx, self.cy = vals

    def matrix(self) -> Float[Array, "3 3"]:
        """K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
        z = jnp.zeros_like(self.fx)
        o = jnp.ones_like(self.fx)
        return jnp.stack(
            [jnp.stack([self.fx, z, self.cx]), jnp.stack([z, self.fy, self.cy]), jnp.stack([z, z, o])]
        )

    def scaled(self, sx: float, sy: float) -> Intrinsics:
        """Intrinsics after resizing the image by (sx, sy), e.g. 640x480 -> 256x192 is (0.4, 0.4).

        Pixel centres map as u' = (u + 1/2) sx - 1/2, so cx' = (cx + 1/2) sx - 1/2.
        """
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def rays(self, height: int, width: int) -> Float[Array, "H W 3"]:
        """K^-1 [u, v, 1] for every pixel: the ray whose z component is 1."""
        v, u = jnp.meshgrid(
            jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij"
        )
        return jnp.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, jnp.ones_like(u)], axis=-1)

    def project(
        self, points: Float[ArrayLike, "*shape 3"]
    ) -> tuple[Float[Array, "*shape 2"], Float[Array, "*shape"]]:
        """Pixel coordinates (u, v) and depth z of camera-frame points; z <= 0 gives garbage uv (mask it)."""
        z = points[..., 2]
        safe_z = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
        u = self.fx * points[..., 0] / safe_z + self.cx
        v = self.fy * points[..., 1] / safe_z + self.cy
        return jnp.stack([u, v], axis=-1), z


def check_intrinsics(intrinsics, name: str = "intrinsics") -> Intrinsics:
    """``intrinsics`` when it is an ``Intrinsics``; one ValueError naming ``name`` otherwise."""
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"{name}: need a fusion_jax.Intrinsics, got {type(intrinsics).__name__}")
    return intrinsics


def backproject(depth: Float[ArrayLike, "H W"], intrinsics: Intrinsics) -> Float[Array, "H W 3"]:
    """Camera-frame 3D points X = d K^-1 [u, v, 1]."""
    depth = check_array(depth, "depth", ndim=2)
    return depth[..., None] * intrinsics.rays(*depth.shape)


def as_pose(pose, name: str = "pose") -> jaxlie.SE3:
    """A camera-to-world ``jaxlie.SE3`` from an SE3 or a (4, 4) homogeneous matrix.

    Concrete values are checked: finite, a rigid transform (R^T R = I, det R = 1, last row 0 0 0 1) or a
    unit quaternion; one ``ValueError`` naming ``name`` otherwise. Traced values pass unchecked.
    """
    if isinstance(pose, jaxlie.SE3):
        wxyz_xyz = check_array(pose.wxyz_xyz, f"{name}.wxyz_xyz", shape=(7,), finite=True)
        if is_concrete(wxyz_xyz):
            check_unit_quaternion(np.asarray(wxyz_xyz)[:4], f"{name} (rotation)")
        return pose
    m = check_array(pose, name, shape=(4, 4))
    if is_concrete(m):
        check_rigid(np.asarray(m), name)
    return jaxlie.SE3.from_matrix(m)


def relative_pose(world_from_keyframe: jaxlie.SE3, world_from_reference: jaxlie.SE3) -> jaxlie.SE3:
    """T_rk = T_wr^-1 T_wk, taking keyframe-camera points into the reference camera."""
    return world_from_reference.inverse() @ world_from_keyframe
