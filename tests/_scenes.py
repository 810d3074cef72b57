"""Analytic test scenes: a textured plane rendered exactly (ray-plane intersection) from known poses."""

from __future__ import annotations

import numpy as np

import fusion_jax as fj


def look_pose(position, rotation_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera-to-world 4x4 with small rotations (degrees, about x then y then z) at ``position``."""
    ax, ay, az = np.deg2rad(rotation_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    t = np.eye(4)
    t[:3, :3] = rz @ ry @ rx
    t[:3, 3] = position
    return t


class Plane:
    """The world plane n . X = offset, with a multi-scale sinusoidal colour texture on it."""

    def __init__(self, normal, offset, seed=0):
        n = np.asarray(normal, float)
        self.normal = n / np.linalg.norm(n)
        self.offset = float(offset)
        a = np.cross(self.normal, [0.0, 1.0, 0.0] if abs(self.normal[1]) < 0.9 else [1.0, 0.0, 0.0])
        self.e1 = a / np.linalg.norm(a)
        self.e2 = np.cross(self.normal, self.e1)
        rng = np.random.default_rng(seed)
        self.freqs = rng.uniform(4.0, 25.0, size=(3, 6, 2)) * rng.choice([-1, 1], size=(3, 6, 2))
        self.phases = rng.uniform(0, 2 * np.pi, size=(3, 6))

    def render(self, world_from_camera, intrinsics: fj.Intrinsics, height, width):
        """(image (H,W,3) float32 in [0,1], depth (H,W) float32, camera-frame normals (H,W,3))."""
        rays = np.asarray(intrinsics.rays(height, width), float)
        r = world_from_camera[:3, :3]
        o = world_from_camera[:3, 3]
        dirs = rays @ r.T
        t = (self.offset - self.normal @ o) / (dirs @ self.normal)
        points = o + t[..., None] * dirs
        a = points @ self.e1
        b = points @ self.e2
        img = np.zeros((height, width, 3))
        for c in range(3):
            for j in range(6):
                img[..., c] += np.sin(self.freqs[c, j, 0] * a + self.freqs[c, j, 1] * b + self.phases[c, j])
        img = 0.5 + img / 12.0
        n_cam = r.T @ self.normal
        if n_cam @ (r.T @ (points[height // 2, width // 2] - o)) > 0:
            n_cam = -n_cam  # face the camera
        normals = np.broadcast_to(n_cam, (height, width, 3))
        return img.astype(np.float32), t.astype(np.float32), normals.astype(np.float32)


def small_config(width=64, height=48, **kw) -> fj.FusionConfig:
    return fj.FusionConfig(width=width, height=height, **kw)


def intrinsics_for(width, height) -> fj.Intrinsics:
    """A ~60 degree horizontal field of view pinhole camera for a W x H image."""
    f = 0.85 * width
    return fj.Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2)
