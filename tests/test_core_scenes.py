"""Analytic scenes: planes seen from known poses, depth extraction, gradients, bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from _scenes import Plane, intrinsics_for, look_pose, small_config

import fusion_jax as fj

# One worker for the whole module: its fixtures and compiled extractions are shared (pyproject addopts).
pytestmark = pytest.mark.xdist_group("core_scenes")

POSES = [look_pose([0, 0, 0]), look_pose([0.12, 0.0, 0.0]), look_pose([-0.06, 0.09, 0.03], (1.5, 2.0, 0.0))]


def fused_volume(plane, cfg, k, prior=None):
    images = [plane.render(p, k, cfg.height, cfg.width)[0] for p in POSES]
    state = fj.init_keyframe(images[0], POSES[0], prior or fj.uniform_prior(cfg), cfg)
    for image, pose in zip(images[1:], POSES[1:], strict=True):
        state = fj.add_frame(state, image, pose, k, cfg)
    return state


@pytest.mark.parametrize(
    "normal, offset", [([0, 0, -1], -2.0), ([0.35, 0.25, -1.0], -2.2), ([0.0, -0.6, -1.0], -1.2)]
)
def test_photometric_argmax_within_one_bin_of_truth(normal, offset):
    cfg = small_config(96, 72)
    k = intrinsics_for(96, 72)
    plane = Plane(normal, offset)
    _, depth, _ = plane.render(POSES[0], k, 72, 96)
    state = fused_volume(plane, cfg, k)
    est = np.asarray(jnp.argmax(state.probabilities, -1))
    true = np.asarray(fj.depth_to_bin(jnp.asarray(depth), cfg))
    inner = (slice(4, -4), slice(4, -4))  # away from the border, where the other views see the pixel
    assert np.mean(np.abs(est - true)[inner] <= 1) > 0.95
    # A wrong pose (identity) explains the images much worse.
    wrong = fj.init_keyframe(plane.render(POSES[0], k, 72, 96)[0], POSES[0], fj.uniform_prior(cfg), cfg)
    wrong = fj.add_frame(wrong, plane.render(POSES[1], k, 72, 96)[0], np.eye(4), k, cfg)
    est_wrong = np.asarray(jnp.argmax(wrong.probabilities, -1))
    assert np.mean(np.abs(est_wrong - true)[inner] <= 1) < 0.5


@pytest.fixture(scope="module")
def tilted():
    cfg = small_config(64, 48)
    k = intrinsics_for(64, 48)
    plane = Plane([0.4, 0.3, -1.0], -2.0, seed=3)
    _, depth, normals = plane.render(POSES[0], k, 48, 64)
    state = fused_volume(plane, cfg, k)
    prior = fj.Prior(state.probabilities, jnp.asarray(normals), jnp.zeros((48, 64)))
    state = eqx.tree_at(lambda s: s.prior, state, prior)
    return cfg, k, jnp.asarray(depth), state


def l1_rel(d, truth):
    return float(jnp.mean(jnp.abs(d - truth) / truth))


SOLVERS = {
    "newton": fj.StencilNewton(),
    "lbfgs": fj.HierarchicalLBFGS(),
    "gd": fj.PaperGD(),
    "none": fj.NoSolver(),
}


def extract(state, k, cfg, regulariser="normals", init="argmax", solver="newton"):
    reg = {
        "none": fj.NoRegulariser(),
        "tv": fj.TVRegulariser(),
        "normals": fj.NormalRegulariser.from_prior(state.prior),
    }[regulariser]
    solver = SOLVERS.get(solver, solver)
    return fj.extract_depth(state.probabilities, k, cfg, regulariser=reg, solver=solver, init=init)


@pytest.mark.parametrize("solver", ["newton", "lbfgs"])
def test_extraction_with_normals_beats_argmax_and_gd(tilted, solver):
    cfg, k, truth, state = tilted
    none = extract(state, k, cfg, "normals", "argmax", "none")
    gd = extract(state, k, cfg, "normals", "argmax", "gd")
    opt = extract(state, k, cfg, "normals", "argmax", solver)
    assert l1_rel(opt.depth, truth) < 0.5 * l1_rel(none.depth, truth)
    assert float(opt.cost) <= float(gd.cost) <= float(none.cost)
    assert 0 < int(opt.steps) <= SOLVERS["lbfgs"].max_steps + SOLVERS["lbfgs"].polish_steps
    # The other regularisers from both starts; the two solvers split the four (regulariser, init) pairs
    # between them, so each pair is covered and each test compiles half of them.
    pairs = {
        "newton": (("none", "argmax"), ("tv", "expected")),
        "lbfgs": (("none", "expected"), ("tv", "argmax")),
    }
    for regulariser, init in pairs[solver]:
        e = extract(state, k, cfg, regulariser, init, solver)
        ref = extract(state, k, cfg, regulariser, init, "gd")
        assert np.all(np.isfinite(np.asarray(e.depth)))
        assert float(e.cost) <= float(ref.cost) + 1e-3 * abs(float(ref.cost))


def test_newton_reaches_a_lower_cost_than_lbfgs_in_fewer_steps(tilted):
    cfg, k, truth, state = tilted
    newton = extract(state, k, cfg, "normals", "argmax", "newton")
    lbfgs = extract(state, k, cfg, "normals", "argmax", "lbfgs")
    assert float(newton.cost) <= float(lbfgs.cost) + 1e-4 * abs(float(lbfgs.cost))
    assert int(newton.steps) < int(lbfgs.steps)
    # Converged: the same problem solved with a 10x tighter tolerance moves the depth by < 0.1 %.
    tight = extract(state, k, cfg, "normals", solver=fj.StencilNewton(rtol=1e-5, atol=1e-5))
    assert l1_rel(newton.depth, tight.depth) < 1e-3


def test_smoothing_only_moves_depth_off_the_bin_grid(tilted):
    cfg, k, truth, state = tilted
    none = extract(state, k, cfg, "none", "argmax", "none")
    smooth = extract(state, k, cfg, "none", "argmax", "newton")
    assert float(smooth.cost) < float(none.cost)
    assert l1_rel(smooth.depth, truth) < l1_rel(none.depth, truth)


def _fd(f, x, eps):
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = eps
        g.flat[i] = (
            float(f(jnp.asarray(x + e, jnp.float32))) - float(f(jnp.asarray(x - e, jnp.float32)))
        ) / (2 * eps)
    return g


def test_grad_of_fused_volume_wrt_pose_and_prior_matches_finite_differences():
    # A depth range around the plane (1.1-2.2 m) and a loss on interior pixels: every sample of those
    # pixels stays inside the reference image, so the loss is smooth in the pose (no validity flips).
    cfg = small_config(24, 18, num_bins=32, min_depth=1.0, max_depth=2.5)
    k = intrinsics_for(24, 18)
    plane = Plane([0.2, 0.1, -1.0], -1.5, seed=5)
    kf_img = jnp.asarray(plane.render(POSES[0], k, 18, 24)[0])
    ref_img = jnp.asarray(plane.render(POSES[1], k, 18, 24)[0])
    base = fj.as_pose(POSES[1])
    rng = np.random.default_rng(0)
    logits0 = jnp.asarray(rng.normal(size=(18, 24, 32)) * 0.5, jnp.float32)

    def loss(tangent, logits):
        prior = fj.Prior(jax.nn.softmax(logits, -1), jnp.zeros((18, 24, 3)), jnp.zeros((18, 24)))
        state = fj.init_keyframe(kf_img, POSES[0], prior, cfg)
        state = fj.add_frame(state, ref_img, base @ jaxlie.SE3.exp(tangent), k, cfg)
        return jnp.mean(fj.expected_depth(state.probabilities, cfg)[5:-5, 5:-5])

    t0 = jnp.zeros(6)
    g_t, g_l = jax.grad(loss, argnums=(0, 1))(t0, logits0)
    assert np.all(np.isfinite(np.asarray(g_t))) and np.all(np.isfinite(np.asarray(g_l)))
    fd_t = _fd(lambda t: loss(t, logits0), t0, 1e-3)
    np.testing.assert_allclose(np.asarray(g_t), fd_t, rtol=0.05, atol=0.02 * np.abs(fd_t).max())
    # A few prior entries.
    idx = [(3, 4, 10), (9, 12, 20), (15, 20, 5)]
    for i in idx:

        def f(x, i=i):
            return loss(t0, logits0.at[i].set(x[0]))

        fd = _fd(f, np.array([float(logits0[i])]), 1e-2)[0]
        np.testing.assert_allclose(float(g_l[i]), fd, rtol=0.05, atol=1e-5)


def test_bad_input_names_the_argument():
    cfg = small_config(16, 12)
    k = intrinsics_for(16, 12)
    prior = fj.uniform_prior(cfg)
    img = jnp.zeros((12, 16, 3))
    with pytest.raises(ValueError, match=r"image: got shape \(12, 15, 3\), need \(12, 16, 3\)"):
        fj.init_keyframe(jnp.zeros((12, 15, 3)), np.eye(4), prior, cfg)
    # An int image: our check, or first the suite's runtime type checking (jaxtyping + beartype).
    with pytest.raises((ValueError, TypeError), match="image"):
        fj.init_keyframe(jnp.zeros((12, 16, 3), jnp.int32), np.eye(4), prior, cfg)
    with pytest.raises(ValueError, match="image: got an empty array"):
        fj.init_keyframe(jnp.zeros((0, 16, 3)), np.eye(4), prior, cfg)
    bad_pose = np.eye(4)
    bad_pose[0, 3] = np.nan
    state = fj.init_keyframe(img, np.eye(4), prior, cfg)
    with pytest.raises(ValueError, match="world_from_camera: contains non-finite"):
        fj.add_frame(state, img, bad_pose, k, cfg)
    with pytest.raises(ValueError, match=r"world_from_camera: got shape \(3, 4\), need \(4, 4\)"):
        fj.add_frame(state, img, np.eye(4)[:3], k, cfg)
    with pytest.raises(
        ValueError, match=r"prior.probabilities: got shape \(12, 16, 64\), need \(12, 16, 32\)"
    ):
        fj.init_keyframe(img, np.eye(4), prior, small_config(16, 12, num_bins=32))
    with pytest.raises((ValueError, TypeError), match="regulariser"):
        fj.extract_depth(state.probabilities, k, cfg, regulariser="l2")
    with pytest.raises(ValueError, match="min_depth"):
        fj.FusionConfig(min_depth=5.0, max_depth=1.0)
    with pytest.raises(ValueError, match="Intrinsics.fx must be a scalar"):
        fj.Intrinsics(np.ones(2), 1.0, 0.0, 0.0)
