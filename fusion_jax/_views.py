"""View selection for photo collections: which frames become keyframes and which frames each one fuses.

The sequential inlier policy (``reconstruct`` without ``views``) suits a video-rate sequence, where the
next frames are the ones that overlap. A photo set (or any SfM / COLMAP model) is not ordered that way:
a keyframe's neighbours in file order may not overlap it at all. As multi-view stereo does (COLMAP's
patch-match source selection), the model's sparse points say which frames see the same surface:

    shared(i, j)  = the 3D points both frames observe,
    angle(p, i, j) = the triangulation angle of point p between the two camera centres,
    score(i, j)   = sum over shared p with angle >= min_angle of min(1, angle / full_angle)

so a pair with many common points and a baseline wide enough to triangulate them scores high, a pair
with no baseline (the same viewpoint) scores 0. Each keyframe fuses its ``references`` best-scoring
frames (those with at least ``min_shared`` such points). Keyframes are chosen greedily, as a cover of
the sparse points: the frame that observes the most points no keyframe observes yet (among frames with
enough references), until the best one would add fewer than ``min_new`` of its points as new.

Host-side numpy on the model's points (I/O-side data, not the numerical core).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

MIN_ANGLE_DEG = 1.0  # below it a point does not constrain depth (COLMAP's min_triangulation_angle)
FULL_ANGLE_DEG = 5.0  # a point's weight grows with its angle up to here
DEFAULT_REFERENCES = 4
MIN_SHARED = 20  # points a reference must share with its keyframe (at >= MIN_ANGLE_DEG)
MIN_NEW = 0.25  # a new keyframe must add this fraction of its points to the cover


@dataclasses.dataclass(frozen=True)
class ViewPlan:
    """One keyframe (frame index) and the frames fused into it, best first."""

    keyframe: int
    references: tuple[int, ...]


def covisibility_scores(
    poses: np.ndarray, point_ids: Sequence[np.ndarray], points_xyz: Mapping[int, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """(N, N) score(i, j) of the module docstring (0 on the diagonal), and the (N, N) counts of shared
    points at >= MIN_ANGLE_DEG."""
    n = len(point_ids)
    centres = np.asarray(poses, np.float64)[:, :3, 3]
    observed = [set(np.asarray(p).tolist()) for p in point_ids]
    score = np.zeros((n, n))
    shared = np.zeros((n, n), np.int64)
    min_cos = np.cos(np.deg2rad(MIN_ANGLE_DEG))
    for i in range(n):
        for j in range(i + 1, n):
            common = observed[i] & observed[j]
            if not common:
                continue
            xyz = np.array([points_xyz[p] for p in common if p in points_xyz], np.float64).reshape(-1, 3)
            a = xyz - centres[i]
            b = xyz - centres[j]
            cos = np.sum(a * b, -1) / np.maximum(
                np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12
            )
            ok = cos <= min_cos
            angle = np.rad2deg(np.arccos(np.clip(cos[ok], -1.0, 1.0)))
            score[i, j] = score[j, i] = float(np.sum(np.minimum(1.0, angle / FULL_ANGLE_DEG)))
            shared[i, j] = shared[j, i] = int(ok.sum())
    return score, shared


def select_views(
    poses: np.ndarray,
    point_ids: Sequence[np.ndarray],
    points_xyz: Mapping[int, np.ndarray],
    *,
    references: int = DEFAULT_REFERENCES,
    min_shared: int = MIN_SHARED,
    min_new: float = MIN_NEW,
) -> list[ViewPlan]:
    """Keyframes and their reference frames by covisibility (module docstring), in frame order.

    Empty when no frame has a reference (no two frames share a triangulated point)."""
    if references < 1:
        raise ValueError(f"references: need >= 1, got {references}")
    n = len(point_ids)
    score, shared = covisibility_scores(poses, point_ids, points_xyz)
    refs = []
    for i in range(n):
        candidates = [
            j for j in np.argsort(-score[i], kind="stable") if j != i and shared[i, j] >= min_shared
        ]
        refs.append(tuple(int(j) for j in candidates[:references]))
    # Prefer keyframes that can fuse the full number of references; fall back to fewer only when none can.
    want = max((len(r) for r in refs), default=0)
    if want == 0:
        return []
    eligible = [i for i in range(n) if len(refs[i]) >= min(want, references)]
    observed = [set(np.asarray(p).tolist()) for p in point_ids]
    covered: set[int] = set()
    chosen: list[int] = []
    while True:
        gains = [(len(observed[i] - covered), i) for i in eligible if i not in chosen]
        if not gains:
            break
        gain, best = max(gains, key=lambda g: (g[0], -g[1]))
        if chosen and gain < min_new * max(len(observed[best]), 1):
            break
        chosen.append(best)
        covered |= observed[best]
    return [ViewPlan(i, refs[i]) for i in sorted(chosen)]


__all__ = ["ViewPlan", "covisibility_scores", "select_views"]
