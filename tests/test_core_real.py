"""Real two-view check on TUM fr1/xyz (frames 1 and 4) from ../shared/data.

The pair moves 3.6 cm, mostly along the optical axis, so at 256x192 a pixel's match moves less than
4 px between 0.7x and 1.4x its true depth: single-pair depth is weak, and the check is made where it
can hold: textured pixels whose match moves more than 2 px over that range. There the median L1-rel of
the photometric argmax depth with the ground-truth pose must beat the identity pose (no motion), and
the likelihood must put more mass than chance near the sensor depth. The mean L1-rel is dominated by a
few far overestimates (L1-rel is unbounded above, below 1 for any underestimate) and is not used.
"""

import jax.numpy as jnp
import numpy as np

import fusion_jax as fj
from fusion_jax.data import load_tum


def test_real_pair_ground_truth_pose_beats_identity(shared_data):
    folder = shared_data / "tum" / "fr1_xyz_two_frames"
    cfg = fj.FusionConfig()
    kf, ref = load_tum(folder, config=cfg).frames
    gt = kf.depth
    grey = kf.image.mean(-1)
    gy, gx = np.gradient(grey)
    textured = (np.hypot(gx, gy) > 0.02) & (gt > 0.1)
    rel = fj.relative_pose(fj.as_pose(kf.world_from_camera), fj.as_pose(ref.world_from_camera))
    safe = jnp.asarray(np.where(gt > 0, gt, 1.0))
    u1, v1, _ = fj.warp_coordinates(safe * 0.7, kf.intrinsics, rel)
    u2, v2, _ = fj.warp_coordinates(safe / 0.7, kf.intrinsics, rel)
    parallax = np.hypot(np.asarray(u1 - u2), np.asarray(v1 - v2))
    pixels = textured & (parallax > 2.0)
    assert pixels.sum() > 1000

    def volume(pose):
        state = fj.init_keyframe(kf.image, kf.world_from_camera, fj.uniform_prior(cfg), cfg)
        return fj.add_frame(state, ref.image, pose, kf.intrinsics, cfg).probabilities

    def median_l1_rel(p):
        d = np.asarray(fj.argmax_depth(p, cfg))
        return float(np.median(np.abs(d - gt)[pixels] / gt[pixels]))

    p_gt, p_id = volume(ref.world_from_camera), volume(kf.world_from_camera)
    assert median_l1_rel(p_gt) < 0.75 * median_l1_rel(p_id), (median_l1_rel(p_gt), median_l1_rel(p_id))
    true_bin = np.asarray(fj.depth_to_bin(jnp.asarray(gt), cfg))
    near = np.abs(np.arange(cfg.num_bins) - true_bin[..., None]) <= 2
    mass_gt = float((np.asarray(p_gt) * near).sum(-1)[pixels].mean())
    mass_id = float((np.asarray(p_id) * near).sum(-1)[pixels].mean())
    assert mass_gt > 1.2 * mass_id, (mass_gt, mass_id)
