"""Pose refinement: a frame's rotation against its keyframe, corrected by depth-marginalised alignment."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from _scenes import small_config

import fusion_jax as fj
from fusion_jax.data._synthetic import camera_pose, default_intrinsics, make_scene, render

W, H = 128, 96
CFG = small_config(W, H, num_bins=32)
K = fj.Intrinsics(*default_intrinsics(W, H))
SCENE = make_scene(0)  # the synthetic room: textured walls and boxes at 2-6 m
KEY_POSE = camera_pose(SCENE, 0.3)
# 2.3 cm to the side and up: a parallax of about 0.005 rad, well below the refinement's max_parallax.
FRAME_POSE = KEY_POSE.copy()
FRAME_POSE[:3, 3] += KEY_POSE[:3, :3] @ np.array([0.02, -0.01, 0.005])


def _keyframe(prior_width=0.3):
    """The keyframe state with a prior right up to a broad log-normal spread around the true depth."""
    image, depth, normals = render(SCENE, KEY_POSE, W, H)
    t = np.log(np.asarray(fj.bin_depths(CFG)))
    p = np.exp(-0.5 * np.square((t - np.log(depth)[..., None]) / prior_width))
    p /= p.sum(-1, keepdims=True)
    prior = fj.Prior(jnp.asarray(p, jnp.float32), normals, np.zeros((H, W), np.float32))
    return fj.init_keyframe(image, KEY_POSE, prior, CFG), depth


def _perturbed(pose, omega_deg):
    """The camera turned by omega (degrees, in its own frame): its centre stays where it is."""
    out = np.array(pose)
    out[:3, :3] = pose[:3, :3] @ np.asarray(jaxlie.SO3.exp(jnp.deg2rad(jnp.asarray(omega_deg))).as_matrix())
    return out


def _residual_deg(world_from_frame) -> np.ndarray:
    """The rotation (degrees, in the frame's camera) from a pose's T_rk to the true one."""
    true = fj.relative_pose(fj.as_pose(KEY_POSE), fj.as_pose(FRAME_POSE))
    got = fj.relative_pose(fj.as_pose(KEY_POSE), fj.as_pose(world_from_frame))
    return np.rad2deg(np.asarray((true.rotation() @ got.rotation().inverse()).log()))


def _parallax_axis() -> np.ndarray:
    t = np.asarray(fj.relative_pose(fj.as_pose(KEY_POSE), fj.as_pose(FRAME_POSE)).translation())
    a = np.cross([0.0, 0.0, 1.0], t)
    return a / np.linalg.norm(a)


def _angle_deg(a: jaxlie.SE3, b) -> float:
    b = fj.as_pose(b)
    return float(jnp.rad2deg(jnp.linalg.norm((a.rotation().inverse() @ b.rotation()).log())))


@pytest.fixture(scope="module")
def scene():
    state, depth = _keyframe()
    image, _, _ = render(SCENE, FRAME_POSE, W, H)
    return state, depth, image


@pytest.mark.parametrize("omega_deg", [(0.5, 0.0, 0.0), (0.0, -0.6, 0.0), (0.0, 0.0, 0.8), (0.4, 0.4, -0.3)])
def test_recovers_a_known_rotation_error(scene, omega_deg):
    """The error across the epipolar lines (off the axis z x t, whose rotation looks like a change of
    depth scale and is held by the tight ``parallax_std``) is corrected."""
    state, _, image = scene
    given = _perturbed(FRAME_POSE, omega_deg)
    refined = fj.refine_pose(state, image, given, K, CFG)
    axis = _parallax_axis()
    before, after = (np.linalg.norm(r - axis * (r @ axis)) for r in map(_residual_deg, (given, refined)))
    assert before > 0.25
    assert after < min(0.5 * before, 0.25), (before, after)
    # The camera centre is the given one: only the rotation is corrected.
    np.testing.assert_allclose(np.asarray(refined.translation()), given[:3, 3], atol=1e-5)


def test_the_right_pose_stays(scene):
    state, _, image = scene
    refined = fj.refine_pose(state, image, FRAME_POSE, K, CFG)
    assert _angle_deg(refined, FRAME_POSE) < 0.1


def test_refined_pose_gives_the_truth_more_evidence(scene):
    """The point of refining: the true depth's bin gains likelihood when the frame is fused at the
    refined pose instead of the given, rotated one."""
    state, depth, image = scene
    given = _perturbed(FRAME_POSE, (0.0, 0.7, -0.4))
    refined = fj.refine_pose(state, image, given, K, CFG)
    truth = np.asarray(fj.depth_to_bin(jnp.asarray(depth), CFG))

    def nll(pose):
        p = np.asarray(fj.add_frame(state, image, pose, K, CFG).probabilities)
        return float(-np.mean(np.log(np.take_along_axis(p, truth[..., None], -1) + 1e-12)))

    assert nll(refined) < nll(given) - 0.1


def test_no_refinement_is_the_given_pose(scene):
    state, _, image = scene
    given = _perturbed(FRAME_POSE, (0.5, 0.0, 0.0))
    out = fj.refine_pose(state, image, given, K, CFG, refinement=fj.NoPoseRefinement())
    np.testing.assert_array_equal(np.asarray(out.as_matrix()), np.asarray(fj.as_pose(given).as_matrix()))


def test_a_refinement_that_is_not_one_is_refused(scene):
    state, _, image = scene
    with pytest.raises(TypeError, match="refinement"):
        fj.refine_pose(state, image, FRAME_POSE, K, CFG, refinement="rotation")


def test_large_parallax_keeps_the_given_pose():
    """Above max_parallax the rotation error matters less than the alignment's own mistakes: no change."""
    state, _ = _keyframe()
    far = KEY_POSE.copy()
    far[:3, 3] += KEY_POSE[:3, :3] @ np.array([0.3, -0.05, 0.02])
    image, _, _ = render(SCENE, far, W, H)
    given = _perturbed(far, (0.5, 0.0, 0.0))
    assert _angle_deg(fj.refine_pose(state, image, given, K, CFG), given) < 1e-4
    # The same frame with the gate opened is refined: the gate, not the data, kept it.
    opened = fj.RotationRefinement(max_parallax=float("inf"))
    assert _angle_deg(fj.refine_pose(state, image, given, K, CFG, refinement=opened), given) > 0.05


def test_the_prior_decides_where_the_images_cannot():
    """A textureless frame gives no evidence: the pose stays as given (the Gaussian prior on omega)."""
    state, _ = _keyframe()
    flat = np.full((H, W, 3), 0.5, np.float32)
    given = _perturbed(FRAME_POSE, (0.5, 0.0, 0.0))
    refined = fj.refine_pose(state, flat, given, K, CFG)
    assert _angle_deg(refined, given) < 1e-3


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.0), (0.3, -0.2, 0.1), (-1.0, 0.7, 1.2)])
def test_quadratic_search_finds_a_quadratic_minimum(centre):
    a = jnp.asarray([[3.0, 0.5, 0.0], [0.5, 2.0, -0.3], [0.0, -0.3, 1.0]])
    c = jnp.asarray(centre)

    def f(x):
        d = x - c
        return 0.5 * d @ a @ d + 2.0

    x = jax.jit(lambda: fj.quadratic_search(f, jnp.zeros(3), 0.5, 3))()
    if max(map(abs, centre)) < 0.75:  # in reach (within 1.5 steps): the fit of a quadratic is exact
        np.testing.assert_allclose(np.asarray(x), centre, atol=1e-4)
    else:  # out of reach: the grid walks towards it, at most one step a round
        assert np.linalg.norm(np.asarray(x) - c) < 0.5 * np.linalg.norm(c)
        assert np.max(np.abs(np.asarray(x))) <= 0.5 + 0.25 + 0.125 + 1e-6
    assert float(f(x)) <= float(f(jnp.zeros(3)))


def test_quadratic_search_never_goes_uphill():
    """A narrow bump, unseen by the grids, sits where the fitted quadratic puts the minimum: the move
    there would raise f, and is refused."""
    c = jnp.asarray([0.3, 0.0, 0.0])

    def f(x):
        d = jnp.sum((x - c) ** 2)
        return d + 10.0 * jnp.exp(-d / 1e-4)

    x = fj.quadratic_search(f, jnp.zeros(3), 0.5, 1)  # one round: the refused move is the only one
    assert float(f(x)) <= float(f(jnp.zeros(3)))
    np.testing.assert_array_equal(np.asarray(x), 0.0)
    # Later rounds, on finer grids, see farther than 1.5 steps and walk instead.
    assert float(f(fj.quadratic_search(f, jnp.zeros(3), 0.5, 3))) < float(f(jnp.zeros(3)))


def test_unknown_weights_are_refused():
    with pytest.raises(ValueError, match="RotationRefinement.weights"):
        fj.RotationRefinement(weights="uniform")
