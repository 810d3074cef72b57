"""Research use: jax.grad through the depth extraction, checked against finite differences, and every
public entry point under an outer jax.jit / jax.vmap / jax.grad with closed-over constants.

The solvers and regularisers are those the library offers (``fj.SOLVERS`` and ``fj.REGULARISERS``). The
gradients need a well-posed optimum: each ray is a discretised Gaussian in depth, near enough (0.4-0.9 m,
where the bins are closer than the KDE bandwidth) that its KDE is unimodal, so a small change of the
volume moves the optimum smoothly. Solver tolerances are tightened so that the finite differences
measure the optimum, not the stopping rule.

The matrix of cases is compile-bound, so the images are tiny (8x6) with 24 bins over 0.3-1.5 m (bins
~6 cm apart at 0.65 m, closer than the KDE bandwidth of 10 cm, as with the default 64 bins over
0.1-12 m at this depth).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fusion_jax as fj

H, W = 6, 8
CFG = fj.FusionConfig(width=W, height=H, num_bins=24, min_depth=0.3, max_depth=1.5)
# Every solver's settings that it has (tight tolerances), and each regulariser's weight.
SOLVER_SETTINGS = {"rtol": 1e-7, "atol": 1e-7, "max_steps": 300}
WEIGHT = {fj.NormalRegulariser: 1e3, fj.TVRegulariser: 1e-2}
F = 7.0
K = fj.Intrinsics(F, F, (W - 1) / 2, (H - 1) / 2)
_RNG = np.random.default_rng(0)
PATTERN = jnp.asarray(_RNG.uniform(-1, 1, (H, W)).astype(np.float32))
WEIGHTS = jnp.asarray(_RNG.uniform(0, 1, (H, W)).astype(np.float32))
_U = fj.uniform_prior(CFG)
NORMALS, BOUNDARIES = _U.normals, _U.boundaries


def make_solver(cls):
    fields = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in SOLVER_SETTINGS.items() if k in fields})


def make_regulariser(cls, prior=_U):
    return cls.from_prior(prior, **({"weight": WEIGHT[cls]} if cls in WEIGHT else {}))


def extract(state, solver=fj.StencilNewton, regulariser=fj.NormalRegulariser, init="argmax"):
    """The extraction of a keyframe state, regularised with its prior (the normal term by default)."""
    return fj.extract_depth(
        state.probabilities,
        K,
        CFG,
        regulariser=make_regulariser(regulariser, state.prior),
        solver=make_solver(solver),
        init=init,
    )


def volume_logits(a):
    """Rays centred at 0.65 + 0.15 a pattern metres, std 0.08 m: logits, smooth in a (finite everywhere)."""
    mean = 0.65 + 0.15 * a * PATTERN
    return -((fj.bin_depths(CFG) - mean[..., None]) ** 2) / (2 * 0.08**2)


def volume(a):
    return jax.nn.softmax(volume_logits(a), axis=-1)


def _fd_check(f, a, eps, *, rel=0.05, abs_=1e-4, min_fd=1e-3):
    """jax.grad of f against a central difference, both from one compiled value_and_grad."""
    value_and_grad = jax.jit(jax.value_and_grad(f))
    g = float(value_and_grad(a)[1])
    fd = float((value_and_grad(a + eps)[0] - value_and_grad(a - eps)[0]) / (2 * eps))
    assert np.isfinite(g)
    assert abs(fd) > min_fd  # the check has something to see
    assert g == pytest.approx(fd, rel=rel, abs=abs_), (g, fd)


def _unconverged(solver) -> bool:
    """The solvers whose result depends on where they start (a fixed step count, or none)."""
    return solver in (fj.PaperGD, fj.NoSolver)


@pytest.mark.parametrize("regulariser", fj.REGULARISERS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("solver", fj.SOLVERS, ids=lambda c: c.__name__)
def test_grad_through_extraction_matches_finite_differences(solver, regulariser):
    # gd stops after a fixed number of steps, so its result depends on the start: the expected depth
    # (smooth in a; the argmax start jumps between bins). The converged solvers start at the argmax.
    init = "expected" if _unconverged(solver) else "argmax"
    reg, sol = make_regulariser(regulariser), make_solver(solver)

    def loss(a):
        e = fj.extract_depth(volume(a), K, CFG, regulariser=reg, solver=sol, init=init)
        return jnp.sum(WEIGHTS * e.depth) / (H * W)

    _fd_check(loss, 0.3, 0.01 if _unconverged(solver) else 0.05)


def test_grad_at_the_paper_weight_and_default_solver():
    """The default extraction (StencilNewton, normal term) at the paper's lambda = 1e7 on a 96x128 image:
    the implicit adjoint's multigrid-preconditioned CG converges where lineax.CG ran out of steps."""
    cfg = fj.FusionConfig(width=128, height=96)
    k = fj.Intrinsics(110.0, 110.0, 63.5, 47.5)
    u = fj.uniform_prior(cfg)
    pattern = jax.image.resize(PATTERN, (96, 128), "linear")

    def f(a):
        d = fj.bin_depths(cfg)
        p = jax.nn.softmax(-((d - (1.5 + 0.2 * a * pattern)[..., None]) ** 2) / (2 * 0.2**2), axis=-1)
        return jnp.mean(fj.extract_depth(p, k, cfg, regulariser=fj.NormalRegulariser.from_prior(u)).depth)

    g = jax.jit(jax.grad(f))(0.3)
    assert np.isfinite(float(g)) and float(g) != 0.0


def _scene():
    """A textured keyframe and a reference frame to its side, both of a fronto-parallel plane at 0.6 m."""
    rng = np.random.default_rng(1)
    tex = jax.image.resize(
        jnp.asarray(rng.uniform(size=(4, 6, 3)).astype(np.float32)), (H, W + 4, 3), "cubic"
    )
    keyframe, reference = tex[:, 2 : W + 2], tex[:, 1 : W + 1]  # 1 px shift
    pose = np.eye(4)
    pose[0, 3] = 0.6 / F  # exactly 1 px at 0.6 m
    return keyframe, reference, pose


def test_grad_wrt_pose_and_prior_logits_through_mapper_and_extract():
    keyframe, reference, pose = _scene()
    logits = volume_logits(0.0)

    def f(tx, scale):
        prior = fj.Prior(jax.nn.softmax(scale * logits, axis=-1), NORMALS, BOUNDARIES)
        state = fj.init_keyframe(keyframe, np.eye(4), prior, CFG)
        state = fj.add_frame(state, reference, jnp.asarray(pose).at[0, 3].set(tx), K, CFG)
        return jnp.sum(WEIGHTS * extract(state).depth) / (H * W)

    tx, scale = float(pose[0, 3]), 1.0
    value_and_grad = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))
    g_tx, g_scale = (float(v) for v in value_and_grad(tx, scale)[1])
    for i, (g, h) in enumerate(((g_tx, 1e-3), (g_scale, 2e-2))):
        args_p, args_m = [tx, scale], [tx, scale]
        args_p[i] += h
        args_m[i] -= h
        fd = float((value_and_grad(*args_p)[0] - value_and_grad(*args_m)[0]) / (2 * h))
        assert np.isfinite(g) and abs(fd) > 1e-4
        assert g == pytest.approx(fd, rel=0.1, abs=1e-4), (i, g, fd)


def test_grad_wrt_network_parameters_through_extract():
    """A network's logits added to a unimodal volume (so the optimum is unique): d loss / d params along a
    random direction, through the prior, the fusion and the default extraction."""
    from fusion_jax.network import DepthPriorNet

    model = DepthPriorNet(
        backbone="tiny", num_bins=CFG.num_bins, bottleneck_features=8, decoder_features=(8, 8, 8)
    )
    image = jnp.asarray(np.random.default_rng(2).uniform(size=(1, H, W, 3)).astype(np.float32))
    variables = jax.jit(lambda x: model.init(jax.random.key(0), x, train=False))(image)  # one compile
    rng = np.random.default_rng(3)
    direction = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), x.dtype), variables["params"])
    base = volume_logits(0.0)

    def f(t):
        params = jax.tree.map(lambda p, d: p + t * d, variables["params"], direction)
        out = model.apply({**variables, "params": params}, image, train=False)
        p = jax.nn.softmax(base + out["logits"][0], axis=-1)
        n, b = out["normals"][0], jax.nn.sigmoid(out["boundary_logits"][0])
        state = fj.init_keyframe(image[0], np.eye(4), fj.Prior(p, n, b), CFG)
        return jnp.sum(WEIGHTS * extract(state).depth) / (H * W)

    _fd_check(f, 0.0, 0.01, rel=0.1, abs_=1e-5, min_fd=1e-5)


# --- every public entry point under outer transformations, with closed-over constants --------------


@pytest.fixture(scope="module")
def fused_state():
    keyframe, reference, pose = _scene()
    prior = fj.Prior(volume(0.0), NORMALS, BOUNDARIES)
    return fj.add_frame(fj.init_keyframe(keyframe, np.eye(4), prior, CFG), reference, pose, K, CFG)


@pytest.mark.parametrize("regulariser", fj.REGULARISERS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("solver", fj.SOLVERS, ids=lambda c: c.__name__)
def test_extract_eager_and_vmap_agree(fused_state, solver, regulariser):
    """The same extraction eagerly and under jax.vmap inside an outer jax.jit (each ray of the batch its
    own solve, stopped by its own test)."""
    eager = np.asarray(extract(fused_state, solver, regulariser).depth)
    probs = jnp.stack([fused_state.probabilities] * 2)
    reg, sol = make_regulariser(regulariser), make_solver(solver)

    def depth(p):
        return fj.extract_depth(p, K, CFG, regulariser=reg, solver=sol).depth

    batched = jax.jit(jax.vmap(depth))(probs)
    assert eager.shape == (H, W) and np.all(np.isfinite(eager))
    for got in batched:
        np.testing.assert_allclose(np.asarray(got), eager, rtol=2e-3, atol=2e-3)


def test_extract_under_jit_with_only_closed_over_constants(fused_state):
    """Inside an outer jax.jit whose only inputs are closed-over constants: the case where a per-argument
    "am I traced?" test picked the top-level compilation (whose compiler options JAX refuses inside a
    trace). That choice is the entry point's (``fusion_jax._compile.jit``), the same for every solver
    and regulariser, so the default extraction checks it."""
    eager = np.asarray(extract(fused_state).depth)
    jitted = jax.jit(lambda: extract(fused_state).depth)()
    np.testing.assert_allclose(np.asarray(jitted), eager, rtol=2e-3, atol=2e-3)


@pytest.mark.parametrize("mode", ("eager", "jit", "vmap", "grad"))
def test_mapper_entry_points_under_transformations(mode):
    keyframe, reference, pose = _scene()
    prior = fj.Prior(volume(0.0), NORMALS, BOUNDARIES)

    def pipeline(tx):
        p = jnp.asarray(pose).at[0, 3].set(tx)
        s = fj.init_keyframe(keyframe, np.eye(4), prior, CFG)
        s = fj.add_frame(s, reference, p, K, CFG)
        new = fj.init_keyframe(reference, p, prior, CFG, previous=s, intrinsics=K)
        return fj.inlier_fraction(s, reference, p, K, CFG), jnp.sum(new.probabilities * fj.bin_depths(CFG))

    tx = float(pose[0, 3])
    want = [float(v) for v in pipeline(tx)]
    if mode == "eager":
        got = pipeline(tx)
    elif mode == "jit":
        got = jax.jit(lambda: pipeline(tx))()
    elif mode == "vmap":
        got = [v[0] for v in jax.vmap(pipeline)(jnp.asarray([tx, tx]))]
    else:
        g = jax.grad(lambda t: pipeline(t)[1])(tx)
        assert np.isfinite(float(g))
        return
    np.testing.assert_allclose([float(v) for v in got], want, rtol=1e-4)


def test_a_sweep_over_the_weight_compiles_once(monkeypatch):
    """The regulariser's weight is an array leaf: a sweep over lambda (as train.calibrate's) traces the
    extraction once. Counted at trace time through a function the traced code calls."""
    import fusion_jax._extraction as extraction

    traces = []
    safe_log = extraction.safe_log  # called once per trace of the solver's compilation

    def counting(*args):
        traces.append(1)
        return safe_log(*args)

    monkeypatch.setattr(extraction, "safe_log", counting)
    cfg = fj.FusionConfig(width=W, height=H, num_bins=24, min_depth=0.3, max_depth=1.5, kde_sigma=0.11)
    depths = [
        np.asarray(
            fj.extract_depth(
                volume(0.3), K, cfg, regulariser=fj.NormalRegulariser.from_prior(_U, weight=lam)
            ).depth
        )
        for lam in (1e1, 1e2, 1e3, 1e4)
    ]
    assert len(traces) == 1  # a config of its own: traced here, once
    assert not np.allclose(depths[0], depths[-1])  # the weight did change the result
