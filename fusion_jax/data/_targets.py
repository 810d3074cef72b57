"""Ground-truth training targets from a depth map (numpy): surface normals and occlusion boundaries."""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float

from .._camera import Intrinsics


def _rays(intrinsics, h: int, w: int) -> np.ndarray:
    if isinstance(intrinsics, Intrinsics):
        fx, fy, cx, cy = (
            float(intrinsics.fx),
            float(intrinsics.fy),
            float(intrinsics.cx),
            float(intrinsics.cy),
        )
    else:
        fx, fy, cx, cy = (float(v) for v in intrinsics)
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)


def _tangent(x: np.ndarray, valid: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Derivative of the points along one image axis: central if both neighbours are valid, else one-sided."""
    n = x.shape[axis]

    def shift(a, k, fill):
        # out[i] = a[i + k] along axis, `fill` outside the image
        out = np.full_like(a, fill)
        src = [slice(None)] * a.ndim
        dst = [slice(None)] * a.ndim
        src[axis] = slice(max(k, 0), n + min(k, 0))
        dst[axis] = slice(max(-k, 0), n - max(k, 0))
        out[tuple(dst)] = a[tuple(src)]
        return out

    xp, xm = shift(x, 1, 0.0), shift(x, -1, 0.0)
    vp, vm = shift(valid, 1, False) & valid, shift(valid, -1, False) & valid
    central = vp & vm
    d = np.where(central[..., None], (xp - xm) / 2, np.where(vp[..., None], xp - x, x - xm))
    return d, vp | vm


def normals_from_depth(
    depth: Float[np.ndarray, "H W"], intrinsics
) -> tuple[Float[np.ndarray, "H W 3"], Bool[np.ndarray, "H W"]]:
    """Camera-frame unit normals facing the camera (n . X < 0) and where they are defined.

    n ~ (dX/dv) x (dX/du) of the back-projected points X = d K^-1 [u, v, 1], central differences where both
    neighbours are valid, else the one-sided difference; invalid (n = 0) where the pixel or both neighbours
    along either axis lack depth. A fronto-parallel wall gives n = (0, 0, -1). ``intrinsics`` is an
    ``Intrinsics`` or (fx, fy, cx, cy) of the depth map's resolution.
    """
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    x = np.where(valid[..., None], depth[..., None] * _rays(intrinsics, h, w), 0.0)
    du, ok_u = _tangent(x, valid, axis=1)
    dv, ok_v = _tangent(x, valid, axis=0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    ok = valid & ok_u & ok_v & (norm > 1e-12)
    n = n / np.where(ok, norm, 1.0)[..., None]
    # Orientation: flip so the normal faces the camera centre (the origin).
    flip = np.sum(n * x, axis=-1) > 0
    n = np.where(flip[..., None], -n, n)
    return np.where(ok[..., None], n, 0.0).astype(np.float32), ok


def boundaries_from_depth(
    depth: Float[np.ndarray, "H W"], rel_threshold: float = 0.05
) -> Float[np.ndarray, "H W"]:
    """1 at pixels where a 4-neighbour's depth differs by more than rel_threshold x the nearer depth, else 0.

    Only pairs of valid (> 0) pixels count; both pixels of a jumping pair are marked, so the boundary is
    two pixels wide (the foreground edge and the background it occludes).
    """
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    out = np.zeros(d.shape, dtype=bool)
    for axis in (0, 1):
        a = np.moveaxis(d, axis, 0)
        va = np.moveaxis(valid, axis, 0)
        jump = (np.abs(a[1:] - a[:-1]) > rel_threshold * np.minimum(a[1:], a[:-1])) & va[1:] & va[:-1]
        o = np.moveaxis(out, axis, 0)
        o[1:] |= jump
        o[:-1] |= jump
    return out.astype(np.float32)
