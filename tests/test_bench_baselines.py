"""eval.bench's OpenCV baselines compute the same cost volume as fj.photometric_cost_volume."""

import numpy as np
from _scenes import Plane, intrinsics_for, look_pose, small_config

import fusion_jax as fj
from eval.bench import cost_volume_rel_diff, opencv_homography_sweep, opencv_plane_sweep


def test_homography_sweep_matches_cost_volume_and_remap_sweep():
    cfg = small_config(64, 48)
    k = intrinsics_for(64, 48)
    plane = Plane([0.3, 0.2, -1.0], -2.0, seed=5)
    poses = [look_pose([0, 0, 0]), look_pose([0.1, 0.03, 0.0])]
    kf, ref = (plane.render(p, k, 48, 64)[0] for p in poses)
    world_from = [np.asarray(fj.as_pose(p).as_matrix()) for p in poses]
    rel = np.linalg.inv(world_from[1]) @ world_from[0]
    pose_rk = fj.relative_pose(fj.as_pose(poses[0]), fj.as_pose(poses[1]))
    ours, valid = fj.photometric_cost_volume(kf, ref, k, pose_rk, cfg)
    homography = np.moveaxis(opencv_homography_sweep(np.asarray(kf), np.asarray(ref), k, rel, cfg), 0, -1)
    remap = np.moveaxis(opencv_plane_sweep(np.asarray(kf), np.asarray(ref), k, rel, cfg), 0, -1)
    full = np.asarray(fj.box_sum_3x3(np.asarray(valid, np.float32))) == 9
    assert full.mean() > 0.3  # the comparison covers most of the volume
    # cv2 interpolates with 5-bit fixed-point weights (a 1/32 pixel grid), which on sharp texture moves
    # a patch's SSD by up to ~10 %; typically far less.
    for theirs in (homography, remap):
        assert cost_volume_rel_diff(ours, valid, theirs) < 0.2
        rel = np.abs(np.asarray(ours) - theirs)[full] / np.maximum(np.abs(theirs[full]), 1.0)
        assert np.median(rel) < 2e-2  # a wrong warp direction gives O(1)
    # Both baselines sample the same points (one by homography, one by per-pixel maps).
    assert cost_volume_rel_diff(homography, valid, remap) < 1e-2
