"""Deterministic synthetic indoor RGB-D sequences (numpy ray casting), written in TUM layout.

A seed fixes everything: a room (floor, four walls, ceiling), furniture-like boxes (axis-aligned and rotated
about the vertical), thin panels at several tilts (planes at other orientations), per-surface procedural
textures in surface coordinates (value noise, stripes, checkers; a few surfaces deliberately flat), simple
view-independent shading (so colour is multi-view consistent, like a Lambertian scene), and a smooth camera
path with ~0.8 m of translation and some rotation looking into the room.

Output folder (read it with ``load_tum``):
``rgb/<t>.png`` 8-bit, ``depth/<t>.png`` 16-bit z-depth x 5000 (0 = none), ``rgb.txt``, ``depth.txt``
(depth stamps a few ms off the rgb stamps so association is exercised), ``groundtruth.txt`` (camera-to-world
at 3x the frame rate, the frame times among the samples), ``intrinsics.txt`` (``fx fy cx cy width height``),
``normals/<t>.png`` (camera-frame unit normals facing the camera, 16-bit RGB PNG of (n + 1) / 2 * 65535, file
channel R = n.x, G = n.y, B = n.z; (0, 0, 0) = none), ``boundaries/<t>.png`` (8-bit, 255 = occlusion
boundary, from ``boundaries_from_depth`` at full resolution) and ``scene.json`` (generator, version, seed...).

Opt-in realism for training data (``write_synthetic_sequence(photos=..., realistic=True)``, see
``dress_scene``): textures cropped from real photos, coloured point lights with ambient and soft occlusion
(still Lambertian), camera noise in the rgb files and Kinect-like noise, quantisation and holes in the depth
files. Off by default; the default output is exactly that of the procedural generator.

``DEFAULT_EVAL_SEED`` is the embedded evaluation scene: training must never use it (train on other seeds).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ._atomic import atomic_dir
from ._frame import DataError
from ._targets import boundaries_from_depth
from ._tum import matrix_to_quat

DEFAULT_EVAL_SEED = 2020  # the embedded eval scene; training must use other seeds
VERSION = 1  # bump when the rendered output changes, so cached folders are regenerated
FRAME_RATE = 30.0
BASE_TIME = 1000.0
FOCAL = 525.0  # at 640x480; scaled with the resolution

_ROOM = np.array([[-2.6, 2.6], [-1.8, 4.2], [0.0, 2.7]])  # x, y, z (z up) extents in metres


# --- procedural textures --------------------------------------------------------------------------


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) per integer lattice point (integer hash, no state)."""
    # uint32 arithmetic wraps modulo 2^32, which is what the hash wants (and is cheaper than masking int64).
    h = ix.astype(np.int32).view(np.uint32) * np.uint32(374761393)
    h += iy.astype(np.int32).view(np.uint32) * np.uint32(668265263) + np.uint32(
        (seed * 2654435761) & 0xFFFFFFFF
    )
    h = (h ^ (h >> np.uint32(13))) * np.uint32(1274126177)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _value_noise(a: np.ndarray, b: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
    """Smooth multi-octave value noise in [0, 1] of surface coordinates (already scaled to lattice units)."""
    a, b = a.astype(np.float32), b.astype(np.float32)
    total = np.zeros_like(a)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        ia, ib = np.floor(a), np.floor(b)
        fa, fb = a - ia, b - ib
        fa, fb = fa * fa * (3 - 2 * fa), fb * fb * (3 - 2 * fb)  # smoothstep: continuous derivative
        s = seed * 31 + o
        v00, v10 = _hash(ia, ib, s), _hash(ia + 1, ib, s)
        v01, v11 = _hash(ia, ib + 1, s), _hash(ia + 1, ib + 1, s)
        total += amp * ((v00 * (1 - fa) + v10 * fa) * (1 - fb) + (v01 * (1 - fa) + v11 * fa) * fb)
        norm += amp
        amp *= 0.5
        a, b = a * np.float32(2.0) + np.float32(17.3), b * np.float32(2.0) + np.float32(5.1)
    return total / norm


def _texture(kind: str, a: np.ndarray, b: np.ndarray, p: dict) -> np.ndarray:
    """Mixing weight in [0, 1] between a surface's two colours at surface coordinates (a, b) in metres."""
    if kind == "flat":
        return np.zeros_like(a)
    # Stretched around 0.5 so the noise uses the whole range between the two colours.
    noise = np.clip((_value_noise(a * p["freq"], b * p["freq"], p["seed"]) - 0.5) * 2.5 + 0.5, 0.0, 1.0)
    if kind == "noise":
        return noise
    if kind == "stripes":
        s = 0.5 + 0.5 * np.sin(2 * np.pi * (a * np.cos(p["angle"]) + b * np.sin(p["angle"])) / p["period"])
        return 0.7 * s + 0.3 * noise
    # checkers
    c = ((np.floor(a / p["period"]) + np.floor(b / p["period"])) % 2).astype(np.float32)
    return 0.75 * c + 0.25 * noise


# --- scene ----------------------------------------------------------------------------------------


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _surface(rng: np.random.Generator, kind: str | None = None) -> dict:
    kind = kind or str(rng.choice(["noise", "stripes", "checkers", "noise"]))
    c0 = rng.uniform(0.35, 0.95, 3)
    c1 = np.clip(c0 * rng.uniform(0.15, 0.45) + rng.uniform(0.0, 0.2, 3), 0, 1)  # strong contrast
    return {
        "kind": kind,
        "c0": c0,
        "c1": c1,
        "freq": float(rng.uniform(6.0, 14.0)),  # noise lattice cells per metre (7-17 cm, finer octaves)
        "period": float(rng.uniform(0.12, 0.35)),
        "angle": float(rng.uniform(0, np.pi)),
        "seed": int(rng.integers(0, 2**20)),
    }


def make_scene(seed: int) -> dict:
    """The boxes of a scene: each has centre, rotation (world_from_box), half-extents, a surface per face."""
    rng = np.random.default_rng(seed)
    boxes = []
    room_c = _ROOM.mean(axis=1)
    room_e = (_ROOM[:, 1] - _ROOM[:, 0]) / 2
    # Room: faces 0..5 = -x, +x, -y, +y, floor (-z), ceiling (+z). The ceiling and one wall are textureless.
    room_faces = [_surface(rng) for _ in range(6)]
    room_faces[5] = _surface(rng, "flat")
    room_faces[int(rng.integers(0, 2))] = _surface(rng, "flat")
    room_faces[4] = _surface(rng, "checkers")
    boxes.append({"c": room_c, "r": np.eye(3), "e": room_e, "faces": room_faces, "inside": True})
    # Furniture: boxes standing on the floor, some rotated about the vertical.
    n_boxes = int(rng.integers(5, 8))
    for k in range(n_boxes):
        e = np.array([rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.5), rng.uniform(0.2, 0.7)])
        y = (
            rng.uniform(0.0, 3.4) if k > 0 else rng.uniform(-0.3, 0.3)
        )  # one near box: depths down to ~0.5-1 m
        x = rng.uniform(-1.9, 1.9)
        yaw = 0.0 if k % 2 == 0 else rng.uniform(-0.8, 0.8)
        faces = [_surface(rng) for _ in range(6)]
        if k == 1:
            faces = [_surface(rng, "flat")] * 6  # a textureless object
        boxes.append({"c": np.array([x, y, e[2]]), "r": _rot_z(yaw), "e": e, "faces": faces, "inside": False})
    # Thin panels (planes) at several orientations: tilted about x then turned about z.
    for _ in range(3):
        tilt = rng.uniform(0.35, 1.2) * rng.choice([-1, 1])
        r = _rot_z(rng.uniform(-1.2, 1.2)) @ _rot_x(tilt)
        e = np.array([rng.uniform(0.3, 0.6), 0.015, rng.uniform(0.3, 0.6)])
        c = np.array([rng.uniform(-1.8, 1.8), rng.uniform(0.5, 3.5), rng.uniform(0.6, 1.8)])
        face = _surface(rng)
        boxes.append({"c": c, "r": r, "e": e, "faces": [face] * 6, "inside": False})
    light = np.array([rng.uniform(-1, 1), rng.uniform(0.5, 2.5), 2.5])
    path = {
        "x0": float(rng.uniform(-0.6, -0.3)),
        "x1": float(rng.uniform(0.3, 0.6)),
        "y": float(rng.uniform(-1.3, -1.0)),
        "dy": float(rng.uniform(0.1, 0.35)),
        "z": float(rng.uniform(1.2, 1.5)),
        "dz": float(rng.uniform(0.05, 0.15)),
        "look": np.array([rng.uniform(-0.4, 0.4), 3.0, rng.uniform(0.7, 1.0)]),
        "sweep": float(rng.uniform(0.5, 1.0)),
        "roll": float(rng.uniform(-0.08, 0.08)),
    }
    return {"boxes": boxes, "light": light, "path": path}


def camera_pose(scene: dict, s: float) -> np.ndarray:
    """Camera-to-world 4x4 at path parameter s in [0, 1] (x right, y down, z forward)."""
    p = scene["path"]
    pos = np.array(
        [
            p["x0"] + (p["x1"] - p["x0"]) * s,
            p["y"] + p["dy"] * np.sin(np.pi * s),
            p["z"] + p["dz"] * np.sin(2 * np.pi * s),
        ]
    )
    # The look-at point sweeps sideways less than the camera moves: parallax plus some yaw and pitch.
    target = p["look"] + np.array([p["sweep"] * (0.5 - s), 0.0, 0.2 * np.sin(np.pi * s)])
    f = target - pos
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    roll = p["roll"] * np.sin(np.pi * s)
    right, down = np.cos(roll) * right + np.sin(roll) * down, -np.sin(roll) * right + np.cos(roll) * down
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, down, f, pos
    return m


# --- rendering ------------------------------------------------------------------------------------


def render(scene: dict, world_from_camera: np.ndarray, width: int, height: int, intrinsics=None):
    """Ray-cast one view: (rgb (H,W,3) float32 [0,1], z-depth (H,W) float32 m, camera-frame normals (H,W,3)).

    ``intrinsics`` (fx, fy, cx, cy) defaults to fx = fy = 525 x width/640 and the image centre.
    """
    return _render(scene, world_from_camera, width, height, intrinsics)[:3]


def _render(scene: dict, world_from_camera: np.ndarray, width: int, height: int, intrinsics=None):
    """``render``'s outputs plus (H,W) float32 ``ir_loss``: the view-independent part of the probability that
    a depth sensor returns nothing there (dark or specular surfaces; 0 unless the scene is ``dress``ed
    realistic)."""
    fx, fy, cx, cy = intrinsics or default_intrinsics(width, height)
    rot, org = world_from_camera[:3, :3], world_from_camera[:3, 3]
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    # Rays with camera-frame z = 1, so the ray parameter t of a hit is its z-depth.
    dirs_c = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    # (N,3) @ (3,3) matmuls are slow in numpy; explicit column sums are several times faster.
    dirs = _apply(dirs_c, rot)
    n = dirs.shape[0]
    dcomp = [np.ascontiguousarray(dirs[:, k].reshape(height, width), dtype=np.float32) for k in range(3)]
    best_t = np.full((height, width), np.inf, dtype=np.float32)
    best_key = np.zeros((height, width), dtype=np.int64)  # 6 * box + face, face = 2 * axis + (positive side)
    signs = np.array(list(np.ndindex(2, 2, 2))) * 2 - 1
    with np.errstate(divide="ignore", invalid="ignore"):
        for bi, box in enumerate(scene["boxes"]):
            rb, e = box["r"], box["e"]
            o = rb.T @ (org - box["c"])
            win = (slice(None), slice(None))
            if not box["inside"]:
                # Only rays inside the box's projected bounding rectangle can hit it (when it is in front).
                corners = (box["c"] + (signs * e) @ rb.T - org) @ rot  # camera frame
                if np.all(corners[:, 2] > 1e-3):
                    us = fx * corners[:, 0] / corners[:, 2] + cx
                    vs = fy * corners[:, 1] / corners[:, 2] + cy
                    u0, u1 = max(int(np.floor(us.min())), 0), min(int(np.ceil(us.max())) + 1, width)
                    v0, v1 = max(int(np.floor(vs.min())), 0), min(int(np.ceil(vs.max())) + 1, height)
                    if u0 >= u1 or v0 >= v1:
                        continue
                    win = (slice(v0, v1), slice(u0, u1))
            dw = [c[win] for c in dcomp]
            tn, tf, dl = [], [], []
            for k in range(3):
                # Ray direction in the box frame, per component (float32 arrays: fast, exact enough).
                if np.array_equal(rb[:, k], np.eye(3)[k]):  # axis-aligned: the world component itself
                    dk = dw[k]
                else:
                    dk = (
                        dw[0] * np.float32(rb[0, k])
                        + dw[1] * np.float32(rb[1, k])
                        + dw[2] * np.float32(rb[2, k])
                    )
                inv = np.float32(1.0) / dk
                t1 = np.float32(-e[k] - o[k]) * inv
                t2 = np.float32(e[k] - o[k]) * inv
                tn.append(np.minimum(t1, t2))
                tf.append(np.maximum(t1, t2))
                dl.append(dk)
            if box["inside"]:
                # Camera inside: the hit is where the ray leaves, on the face of the smallest far t.
                t = np.minimum(np.minimum(tf[0], tf[1]), tf[2])
                axis = np.where((tf[0] <= tf[1]) & (tf[0] <= tf[2]), 0, np.where(tf[1] <= tf[2], 1, 2))
                positive = np.where(axis == 0, dl[0] > 0, np.where(axis == 1, dl[1] > 0, dl[2] > 0))
            else:
                t = np.maximum(np.maximum(tn[0], tn[1]), tn[2])
                tfar = np.minimum(np.minimum(tf[0], tf[1]), tf[2])
                t = np.where((t <= tfar) & (t > 1e-6), t, np.inf)
                axis = np.where((tn[0] >= tn[1]) & (tn[0] >= tn[2]), 0, np.where(tn[1] >= tn[2], 1, 2))
                # Entering through the + face means travelling towards -.
                positive = np.where(axis == 0, dl[0] < 0, np.where(axis == 1, dl[1] < 0, dl[2] < 0))
            closer = t < best_t[win]
            best_t[win] = np.where(closer, t, best_t[win])
            best_key[win] = np.where(closer, 6 * bi + 2 * axis + positive, best_key[win])
    best_t, best_key = best_t.reshape(-1), best_key.reshape(-1)

    best_t = best_t.astype(np.float64)
    hit = np.isfinite(best_t)
    pts = org + dirs * np.where(hit, best_t, 0.0)[:, None]
    color = np.zeros((n, 3))
    normals_c = np.zeros((n, 3))
    ir_loss = np.zeros(n)
    light = scene["light"]
    # Shade surface by surface: one sort groups the pixels by (box, face).
    key = np.where(hit, best_key, -1)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    for kk in np.unique(sorted_key):
        if kk < 0:
            continue
        sel = order[np.searchsorted(sorted_key, kk, "left") : np.searchsorted(sorted_key, kk, "right")]
        bi, fi = divmod(int(kk), 6)
        box = scene["boxes"][bi]
        axis, positive = fi // 2, fi % 2
        nl = np.zeros(3)
        nl[axis] = 1.0 if positive else -1.0
        nw = box["r"] @ nl
        rel = pts[sel] - box["c"]
        a, b = (_dot(rel, box["r"][:, k]) for k in range(3) if k != axis)  # surface coordinates (m)
        surf = box["faces"][fi]
        if "photo" in surf:
            albedo = _photo_albedo(scene["photos"][surf["photo"]], a, b, surf)
        else:
            wgt = _texture(surf["kind"], a, b, surf)[:, None]
            albedo = surf["c0"] * (1 - wgt) + surf["c1"] * wgt
        if "lights" in scene:
            loc = [_dot(rel, box["r"][:, k]) for k in range(3)]  # box-frame coordinates (for the occlusion)
            color[sel] = albedo * _shade(scene, bi, fi, nw, pts[sel], loc)
            ir_loss[sel] = _ir_loss(surf, albedo, a, b)
        else:
            # View-independent shading from a point light (cosine and gentle falloff) plus ambient.
            to_l = light - pts[sel]
            dist = np.sqrt(_dot(to_l * to_l, np.ones(3)))
            cos = np.abs(_dot(to_l, nw)) / dist  # abs: both sides of a thin panel are lit
            shade = 0.45 + 0.55 * cos / (1 + 0.05 * dist**2)
            color[sel] = albedo * shade[:, None]
        nc = rot.T @ nw  # camera frame
        # Face the camera: n . ray < 0 (flip per pixel: a thin panel is seen from either side).
        towards = _dot(dirs_c[sel], nc) > 0
        normals_c[sel] = np.where(towards[:, None], -nc, nc)
    depth = np.where(hit, best_t, 0.0)
    return (
        np.clip(color, 0, 1).reshape(height, width, 3).astype(np.float32),
        depth.reshape(height, width).astype(np.float32),
        normals_c.reshape(height, width, 3).astype(np.float32),
        ir_loss.reshape(height, width).astype(np.float32),
    )


def _apply(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """x @ m.T for (N, 3) x and a 3x3 m."""
    return np.stack([x[:, 0] * m[i, 0] + x[:, 1] * m[i, 1] + x[:, 2] * m[i, 2] for i in range(3)], axis=1)


def _dot(x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """x @ v for (N, 3) x and a 3-vector v."""
    return x[:, 0] * v[0] + x[:, 1] * v[1] + x[:, 2] * v[2]


def default_intrinsics(width: int, height: int) -> tuple[float, float, float, float]:
    """fx = fy = 525, cx = 319.5, cy = 239.5 at 640x480, scaled (centre convention) to other sizes."""
    s = width / 640.0
    return (FOCAL * s, FOCAL * height / 480.0, (width - 1) / 2.0, (height - 1) / 2.0)


# --- realism (opt-in): photo textures, coloured lights, sensor noise and holes -------------------------

PHOTO_SIDE = 480  # photos are downsampled once to this longer side: enough texels, ~0.5 MB each as uint8
KINECT_BF = 0.075 * 580.0  # Kinect v1 baseline (m) x focal (px at 640x480): its disparity-to-depth constant
_LUMA = np.array([0.2126, 0.7152, 0.0722])
# Approximate sRGB colour of black-body light (warm bulbs to daylight), interpolated in kelvin.
_KELVIN = np.array([2700.0, 3500.0, 4500.0, 5500.0, 6500.0])
_KELVIN_RGB = np.array(
    [[1.0, 0.72, 0.42], [1.0, 0.80, 0.60], [1.0, 0.89, 0.79], [1.0, 0.96, 0.92], [1.0, 1.0, 1.0]]
)


def _light_colour(kelvin: float) -> np.ndarray:
    """RGB of a light of this colour temperature at unit luminance (the temperature sets hue, not power)."""
    rgb = np.array([np.interp(kelvin, _KELVIN, _KELVIN_RGB[:, c]) for c in range(3)])
    return rgb / (rgb @ _LUMA)


def _load_photo(path: str | Path) -> np.ndarray:
    """One photo as RGB uint8, area-downsampled to at most PHOTO_SIDE on its longer side (small in memory)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"cannot read photo {path}")
    h, w = img.shape[:2]
    s = PHOTO_SIDE / max(h, w)
    if s < 1:
        img = cv2.resize(img, (max(2, round(w * s)), max(2, round(h * s))), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[..., ::-1])  # cv2 reads BGR


def _photos_key(photos) -> dict:
    """Cache key of a photo list: its length and a digest of the files' bytes in order (not their paths)."""
    total = hashlib.sha256()
    for p in photos:
        try:
            total.update(hashlib.sha256(Path(p).read_bytes()).digest())
        except OSError as e:
            raise DataError(f"cannot read photo {p}: {e}") from e
    return {"count": len(photos), "sha256": total.hexdigest()}


def dress_scene(scene: dict, seed: int, photos=None, realistic: bool = False) -> dict:
    """A copy of ``make_scene``'s scene with the opt-in realism; ``scene`` itself is not changed.

    ``photos`` (image paths): every textured face gets a crop of one photo (chosen by the seed) in place of
    its procedural texture; only the chosen photos are loaded, each once. ``realistic``: 1-3 point lights of
    random colour temperature, a coloured ambient term, a soft occlusion darkening, per-surface depth-sensor
    dropout (dark, specular) and the sensor parameters ``write_synthetic_sequence`` applies. All draws come
    from an own random stream, so ``make_scene``'s geometry, the procedural textures and the default output
    are exactly as without it.
    """
    rng = np.random.default_rng([int(seed), 0x7E47])
    scene = dict(scene)
    n_photos = len(photos) if photos else 0
    chosen: dict[int, int] = {}  # photo list index -> index into scene["photos"]
    boxes = []
    for bi, box in enumerate(scene["boxes"]):
        faces = []
        for fi, surf in enumerate(box["faces"]):
            surf = dict(surf)
            if n_photos and surf["kind"] != "flat":  # flat faces stay textureless
                surf["photo"] = chosen.setdefault(int(rng.integers(n_photos)), len(chosen))
                surf["crop"] = (*rng.uniform(0, 1, 2), *rng.uniform(0.5, 1.0, 2))  # x0, y0, w, h fractions
                surf["texels_per_m"] = float(rng.uniform(90.0, 300.0))  # tiles 0.8-5 m
                surf["offset"] = rng.uniform(0, 1000, 2)
                surf["swap"] = bool(rng.integers(2))  # the photo's rows along either surface axis
                surf["gain"] = float(rng.uniform(0.8, 1.15))
            if realistic:
                # Shiny surfaces: some furniture, the floor more often (polished tiles, wood).
                surf["specular"] = bool(rng.random() < (0.35 if (bi, fi) == (0, 4) else 0.12))
                surf["ir_seed"] = int(rng.integers(0, 2**20))
            faces.append(surf)
        boxes.append(dict(box, faces=faces))
    scene["boxes"] = boxes
    if chosen:
        scene["photos"] = [None] * len(chosen)
        for k, j in chosen.items():
            scene["photos"][j] = _load_photo(photos[k])
    if realistic:
        n_lights = int(rng.integers(1, 4))
        power = rng.uniform(0.5, 1.0, n_lights)
        power *= rng.uniform(0.8, 1.1) / power.sum()
        scene["lights"] = [
            {
                "pos": np.array([rng.uniform(-2.2, 2.2), rng.uniform(-1.0, 3.8), rng.uniform(2.0, 2.6)]),
                "rgb": _light_colour(rng.uniform(2700.0, 6500.0)) * power[k],
            }
            for k in range(n_lights)
        ]
        scene["ambient"] = _light_colour(rng.uniform(4000.0, 7000.0)) * rng.uniform(0.22, 0.35)
        scene["exposure"] = float(rng.uniform(1.3, 1.7))
        # Boxes standing on the floor (not the room, not the floating panels): their contacts are darkened.
        scene["on_floor"] = [
            i for i, b in enumerate(boxes) if not b["inside"] and abs(b["c"][2] - b["e"][2]) < 1e-9
        ]
        scene["camera"] = {
            "blur": float(rng.uniform(0.3, 0.7)),  # lens/demosaic blur, sigma in output pixels
            "vignette": float(rng.uniform(0.1, 0.3)),  # brightness loss at the image corners
            "shot": float(rng.uniform(2e-4, 8e-4)),  # shot-noise variance per unit intensity
            "read": float(rng.uniform(0.003, 0.008)),  # Gaussian read-noise sigma
        }
    return scene


def _mirror(i: np.ndarray, n: int) -> np.ndarray:
    """Integer texel index i folded into [0, n) by mirrored tiling (continuous across the tile seams)."""
    m = i % (2 * n)
    return np.where(m < n, m, 2 * n - 1 - m)


def _photo_albedo(photo: np.ndarray, a: np.ndarray, b: np.ndarray, surf: dict) -> np.ndarray:
    """(N, 3) colour in [0, 1] of a photo crop at surface coordinates (a, b) in metres (bilinear, mirrored).

    Mapped in surface coordinates, like the procedural textures, so the texture sticks to the surface and
    every view sees the same colour at the same point.
    """
    h, w = photo.shape[:2]
    fx0, fy0, fw, fh = surf["crop"]
    cw, ch = max(2, round(fw * w)), max(2, round(fh * h))
    x0, y0 = round(fx0 * (w - cw)), round(fy0 * (h - ch))
    if surf["swap"]:
        a, b = b, a
    s = surf["texels_per_m"]
    x, y = a * s + surf["offset"][0], -b * s + surf["offset"][1]  # -b: a wall's up is the photo's up
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = (x - ix)[:, None], (y - iy)[:, None]
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    xa, xb = _mirror(ix, cw) + x0, _mirror(ix + 1, cw) + x0
    ya, yb = _mirror(iy, ch) + y0, _mirror(iy + 1, ch) + y0
    top = photo[ya, xa] * (1 - fx) + photo[ya, xb] * fx
    bottom = photo[yb, xa] * (1 - fx) + photo[yb, xb] * fx
    return np.clip((top * (1 - fy) + bottom * fy) * (surf["gain"] / 255.0), 0.0, 1.0)


def _occlusion(scene: dict, bi: int, fi: int, pts: np.ndarray, loc: list) -> np.ndarray:
    """(N,) soft ambient-occlusion-like factor in (0, 1]: darker near room edges/corners and box contacts.

    Analytic (no rays, so cheap): exponential falloff with the distance to the adjacent walls, to the
    footprint of a box standing on the floor, or (on a box's sides) to the floor. A function of the surface
    point only, so it is view-independent.
    """
    box = scene["boxes"][bi]
    axis = fi // 2
    ao = np.ones(len(pts))
    if box["inside"]:
        for k in range(3):
            if k != axis:
                ao *= 1 - 0.45 * np.exp(-(box["e"][k] - np.abs(loc[k])) / 0.25)
        if fi == 4:  # the floor: darkened around every box standing on it
            for oi in scene["on_floor"]:
                other = scene["boxes"][oi]
                rel = pts - other["c"]
                out = [np.maximum(np.abs(_dot(rel, other["r"][:, k])) - other["e"][k], 0.0) for k in range(2)]
                ao *= 1 - 0.55 * np.exp(-np.hypot(out[0], out[1]) / 0.12)
    elif bi in scene["on_floor"] and axis != 2:
        ao *= 1 - 0.35 * np.exp(-pts[:, 2] / 0.12)
    return ao


def _shade(scene: dict, bi: int, fi: int, nw: np.ndarray, pts: np.ndarray, loc: list) -> np.ndarray:
    """(N, 3) Lambertian irradiance: coloured point lights (cosine, soft falloff) plus ambient x occlusion.

    No specular term and no view-dependent effect, so a point has the same colour in every view (the
    photometric cost volume's assumption).
    """
    box = scene["boxes"][bi]
    n_lit = -nw if box["inside"] else nw  # the visible side: the room's faces look inwards
    thin = box["e"].min() < 0.02  # a thin panel is seen, and lit, from both sides
    direct = np.zeros((len(pts), 3))
    for light in scene["lights"]:
        to_l = light["pos"] - pts
        d2 = _dot(to_l * to_l, np.ones(3))
        cos = _dot(to_l, n_lit) / np.sqrt(d2)
        cos = np.abs(cos) if thin else np.maximum(cos, 0.0)
        direct += (cos / (1 + 0.08 * d2))[:, None] * light["rgb"]
    ao = _occlusion(scene, bi, fi, pts, loc)[:, None]
    return scene["exposure"] * (scene["ambient"] * ao + direct * np.sqrt(ao))


def _ir_loss(surf: dict, albedo: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) view-independent probability of no depth: dark albedo, and blotches on specular surfaces."""
    p = np.clip((0.1 - albedo @ _LUMA) / 0.07, 0.0, 1.0) * 0.8  # too little structured light comes back
    if surf.get("specular"):
        # Reflections send the pattern away in patches; fixed on the surface (stable across views).
        blotch = _value_noise(a * 3.0, b * 3.0, surf["ir_seed"], octaves=2)
        p = np.maximum(p, np.clip((blotch - 0.55) / 0.08, 0.0, 1.0))
    return p


def _sensor_rgb(rgb: np.ndarray, cam: dict, rng: np.random.Generator) -> np.ndarray:
    """Camera-like image: slight blur, vignetting, then shot (signal-dependent) plus Gaussian read noise."""
    h, w = rgb.shape[:2]
    img = cv2.GaussianBlur(rgb, (0, 0), cam["blur"])
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    r2 = ((u - cx) ** 2 + (v - cy) ** 2) / (cx * cx + cy * cy)
    img = img * (1 - cam["vignette"] * r2)[..., None]
    sigma = np.sqrt(cam["shot"] * np.maximum(img, 0) + cam["read"] ** 2)
    return np.clip(img + sigma * rng.standard_normal(img.shape, dtype=np.float32), 0.0, 1.0)


def kinect_sigma(z: np.ndarray) -> np.ndarray:
    """Kinect v1 axial depth noise (m) at depth z (m): 0.0012 + 0.0019 (z - 0.4)^2 (Nguyen et al. 2012)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def _sensor_depth(depth, normals, ir_loss, intrinsics, rng: np.random.Generator) -> np.ndarray:
    """Kinect-like depth (float64 m, 0 = none) from the exact render.

    Holes at grazing angles, on dark/specular surfaces (``ir_loss``), in thin bands on the far side of depth
    discontinuities (the projector's shadow and mixed pixels), random dropouts beyond ~4 m and below the
    0.45 m minimum range; depth-dependent Gaussian noise, then quantised in 1/8-pixel disparity as a Kinect.
    """
    h, w = depth.shape
    z = depth.astype(np.float64)
    valid = z > 0
    fx, fy, cx, cy = intrinsics
    v, u = np.mgrid[0:h, 0:w]
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones((h, w))], axis=-1)
    cos_inc = np.abs(np.sum(normals * ray, axis=-1)) / np.linalg.norm(ray, axis=-1)
    p = np.maximum(ir_loss, np.clip((0.25 - cos_inc) / 0.12, 0.0, 1.0))  # grazing: the pattern smears out
    p = np.maximum(p, np.clip((z - 4.0) / 2.0, 0.0, 1.0) * 0.5)  # far: too little light comes back
    r = max(1, round(w / 320))
    nearest = cv2.erode(np.where(valid, depth, np.inf).astype(np.float32), np.ones((3, 2 * r + 1), np.uint8))
    band = valid & (z - nearest > 0.03 * z + 0.02)
    p = np.where(band, np.maximum(p, 0.9), p)
    keep = valid & (rng.random((h, w)) >= p)
    z = z + kinect_sigma(z) * rng.standard_normal((h, w))
    disparity = np.round(KINECT_BF / np.maximum(z, 1e-3) * 8.0) / 8.0
    z = KINECT_BF / np.maximum(disparity, 1e-9)
    return np.where(keep & (z >= 0.45), z, 0.0)


# --- writing --------------------------------------------------------------------------------------


def _scene_meta(
    seed: int,
    num_frames: int,
    width: int,
    height: int,
    realistic: bool = False,
    photos_key: dict | None = None,
) -> dict:
    """scene.json's content, also the cache key: a folder whose scene.json differs is regenerated."""
    meta = {
        "generator": "fusion_jax.data.synthetic",
        "version": VERSION,
        "seed": seed,
        "num_frames": num_frames,
        "width": width,
        "height": height,
    }
    # The realism keys only when used: the default folders' scene.json (and cache key) stay as they were.
    if realistic:
        meta["realistic"] = True
    if photos_key is not None:
        meta["photos"] = photos_key
    return meta


def _read_meta(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "scene.json").read_text())
    except (OSError, ValueError):
        return None


def _frame_time(k: int) -> str:
    """Timestamp string of ground-truth sample k (3 per frame; frame i is sample 3 i)."""
    return f"{BASE_TIME + k / (3 * FRAME_RATE):.6f}"


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise DataError(f"cannot write {path}")


def _write_into(
    folder: Path, seed: int, num_frames: int, width: int, height: int, photos, realistic: bool, meta: dict
) -> None:
    scene = make_scene(seed)
    if photos or realistic:
        scene = dress_scene(scene, seed, photos, realistic)
    for sub in ("rgb", "depth", "normals", "boundaries"):
        (folder / sub).mkdir()
    fx, fy, cx, cy = default_intrinsics(width, height)
    # The calibration's own image size goes with it (see calibration_for).
    (folder / "intrinsics.txt").write_text(f"{fx:.6f} {fy:.6f} {cx:.6f} {cy:.6f} {width} {height}\n")

    def s_of(t: float) -> float:
        return (t - BASE_TIME) / ((num_frames - 1) / FRAME_RATE) if num_frames > 1 else 0.0

    gt_lines = ["# ground truth trajectory", "# synthetic (fusion_jax)", "# timestamp tx ty tz qx qy qz qw"]
    for k in range(-1, 3 * (num_frames - 1) + 2):
        ts = _frame_time(k)
        m = camera_pose(scene, s_of(float(ts)))
        q = matrix_to_quat(m[:3, :3])
        gt_lines.append(ts + " " + " ".join(f"{x:.9f}" for x in (*m[:3, 3], *q)))
    rgb_lines = ["# color images", "# synthetic (fusion_jax)", "# timestamp filename"]
    depth_lines = ["# depth maps", "# synthetic (fusion_jax)", "# timestamp filename"]
    for i in range(num_frames):
        ts = _frame_time(3 * i)
        dts = f"{float(ts) + (0.004 if i % 2 == 0 else -0.003):.6f}"  # a few ms off, as a real Kinect
        rgb, depth, normals, ir_loss = _render(scene, camera_pose(scene, s_of(float(ts))), width, height)
        sensed_rgb, sensed = rgb, depth
        if realistic:
            # The sensor effects go into the rgb and depth files only; normals and boundaries stay exact.
            rng = np.random.default_rng([seed, 0x5E45, i])
            sensed_rgb = _sensor_rgb(rgb, scene["camera"], rng)
            sensed = _sensor_depth(depth, normals, ir_loss, default_intrinsics(width, height), rng)
        _write_png(
            folder / "rgb" / f"{ts}.png",
            cv2.cvtColor(np.round(sensed_rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR),
        )
        raw = np.round(sensed.astype(np.float64) * 5000.0)
        raw[raw > 65535] = 0  # beyond 13.1 m cannot be stored: missing
        _write_png(folder / "depth" / f"{dts}.png", raw.astype(np.uint16))
        enc = np.round((normals.astype(np.float64) + 1) / 2 * 65535).astype(np.uint16)
        enc[depth <= 0] = 0
        _write_png(folder / "normals" / f"{ts}.png", enc[..., ::-1].copy())  # file R = n.x (cv2 writes BGR)
        bnd = boundaries_from_depth(depth)
        _write_png(folder / "boundaries" / f"{ts}.png", (bnd * 255).astype(np.uint8))
        rgb_lines.append(f"{ts} rgb/{ts}.png")
        depth_lines.append(f"{dts} depth/{dts}.png")
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    # scene.json last: its presence marks a complete folder.
    (folder / "scene.json").write_text(json.dumps(meta, indent=1) + "\n")


def write_synthetic_sequence(
    out_dir: str | Path,
    *,
    seed: int = 0,
    num_frames: int = 30,
    width: int = 640,
    height: int = 480,
    photos: Sequence[str | Path] | None = None,
    realistic: bool = False,
) -> Path:
    """Render a synthetic sequence into ``out_dir`` (TUM layout) and return it; reuse it if already there.

    Opt-in realism for training data (the defaults give exactly the original output):
    ``photos`` (image paths, e.g. real training frames; the caller vouches they are not evaluation data):
    every textured surface shows a crop of one of them, mapped in surface coordinates, instead of a
    procedural texture. ``realistic``: coloured point lights, ambient and soft occlusion (still Lambertian),
    camera noise/blur/vignetting in the rgb files and Kinect-like noise, quantisation and holes in the depth
    files (normals and boundaries stay exact). Both go into scene.json (photos by count and content digest),
    so a cached folder written with other options is regenerated.

    Atomic: rendered into a temporary sibling folder, then renamed into place, so an interrupted run leaves
    no half folder. An existing folder with a matching ``scene.json`` is reused; one written by this generator
    with other parameters is replaced; any other existing folder is an error (never overwrite user data).
    """
    for name, val, lo in (("num_frames", num_frames, 1), ("width", width, 8), ("height", height, 8)):
        if isinstance(val, bool) or not isinstance(val, int | np.integer) or val < lo:
            raise DataError(f"{name} must be an int >= {lo}, got {val!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise DataError(f"seed must be a non-negative int, got {seed!r}")
    if not isinstance(realistic, bool):
        raise DataError(f"realistic must be a bool, got {realistic!r}")
    if photos is not None:
        if isinstance(photos, str | bytes | Path) or not isinstance(photos, Sequence) or len(photos) == 0:
            raise DataError(f"photos must be None or a non-empty sequence of image paths, got {photos!r}")
        photos = list(photos)
    out = Path(out_dir)
    photos_key = _photos_key(photos) if photos is not None else None
    want = _scene_meta(int(seed), int(num_frames), int(width), int(height), realistic, photos_key)
    if out.exists():
        meta = _read_meta(out)
        if meta == want:
            return out
        if meta is None or meta.get("generator") != want["generator"]:
            raise DataError(f"{out} exists and is not a synthetic sequence folder (no matching scene.json)")
    try:
        with atomic_dir(out) as tmp:
            _write_into(tmp, int(seed), int(num_frames), int(width), int(height), photos, realistic, want)
    except OSError:
        # Someone else finished the same folder first: keep theirs if it matches.
        if _read_meta(out) != want:
            raise
    return out
