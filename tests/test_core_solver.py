"""The Newton solver's parts: 5-point stencils, multigrid, the regularisers' Hessians, the KDE curvature."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from _scenes import intrinsics_for, small_config

import fusion_jax as fj
from fusion_jax._kde import kde_log_pdf_from_log
from fusion_jax._stencil import prolong, restrict

SHAPES = [(5, 7), (6, 8), (9, 12), (16, 11)]


def random_stencil(shape, seed=0, coupling=1.0):
    """A diagonally dominant (so positive definite) symmetric stencil with random couplings."""
    rng = np.random.default_rng(seed)
    h, w = shape
    right = -coupling * rng.uniform(0.2, 1.0, (h, w - 1))
    down = -coupling * rng.uniform(0.2, 1.0, (h - 1, w))
    centre = np.zeros(shape)
    centre[:, :-1] -= right
    centre[:, 1:] -= right
    centre[:-1] -= down
    centre[1:] -= down
    centre += rng.uniform(1e-3, 1e-2, shape)
    return fj.Stencil(*(jnp.asarray(a, jnp.float32) for a in (centre, right, down)))


@pytest.mark.parametrize("shape", SHAPES)
def test_stencil_is_a_symmetric_matrix(shape):
    s = random_stencil(shape)
    m = np.asarray(jax.jit(fj.Stencil.as_matrix)(s))
    np.testing.assert_allclose(m, m.T, atol=1e-6)
    v = np.random.default_rng(1).normal(size=shape).astype(np.float32)
    np.testing.assert_allclose(np.asarray(s.mv(jnp.asarray(v))).ravel(), m @ v.ravel(), rtol=1e-5, atol=1e-5)
    assert np.linalg.eigvalsh(m).min() > 0


@pytest.mark.parametrize("shape", SHAPES)
def test_restrict_is_the_transpose_of_prolong_and_coarsening_is_galerkin(shape):
    rng = np.random.default_rng(2)
    fine = jnp.asarray(rng.normal(size=shape), jnp.float32)
    coarse = jnp.asarray(rng.normal(size=((shape[0] + 1) // 2, (shape[1] + 1) // 2)), jnp.float32)
    lhs = float(jnp.sum(prolong(coarse, shape) * fine))
    rhs = float(jnp.sum(coarse * restrict(fine)))
    assert abs(lhs - rhs) < 1e-4 * (1 + abs(lhs))
    s = random_stencil(shape)
    np.testing.assert_allclose(
        np.asarray(s.coarsen().mv(coarse)),
        np.asarray(restrict(s.mv(prolong(coarse, shape)))),
        rtol=1e-5,
        atol=1e-5,
    )


def test_multigrid_v_cycle_is_symmetric_positive_definite():
    s = random_stencil((24, 32), seed=3)
    mg = fj.Multigrid(s)
    assert len(mg.levels) > 1
    m = np.asarray(jax.jit(jax.vmap(lambda e: mg.mv(e.reshape(24, 32)).ravel()))(jnp.eye(24 * 32)))
    np.testing.assert_allclose(m, m.T, atol=1e-4 * np.abs(m).max())
    assert np.linalg.eigvalsh(0.5 * (m + m.T)).min() > 0


def normal_problem(h=48, w=64, lam=1e7):
    """The normal term's Hessian of a tilted plane with a few masked pixels, plus the KDE's 1 / sigma^2."""
    cfg = small_config(w, h)
    k = intrinsics_for(w, h)
    rng = np.random.default_rng(4)
    normals = np.tile(np.array([0.3, 0.2, -1.0]) / np.linalg.norm([0.3, 0.2, -1.0]), (h, w, 1))
    normals = normals + 0.05 * rng.normal(size=normals.shape)
    boundaries = (rng.uniform(size=(h, w)) > 0.97).astype(np.float32)
    hess = fj.NormalRegulariser(
        jnp.asarray(normals, jnp.float32), jnp.asarray(boundaries), weight=1.0
    ).unweighted_hessian(k.rays(h, w))
    centre = 1.0 / cfg.kde_sigma**2 + lam * hess.centre
    return fj.Stencil(centre, lam * hess.right, lam * hess.down)


def test_multigrid_cg_solves_the_ill_conditioned_normal_system():
    s = normal_problem()
    b = jnp.asarray(np.random.default_rng(5).normal(size=s.centre.shape), jnp.float32)

    def residual(x):
        return float(jnp.linalg.norm(s.mv(x) - b) / jnp.linalg.norm(b))

    # 15 steps reach 1.4e-3, near float32's floor for entries of 1e7 (10 steps: 1.9e-2).
    assert residual(fj.solve_stencil(s, b, 15)) < 5e-3

    # Jacobi-preconditioned CG, the same 15 steps: far from it (the system is as hard as a Laplacian).
    def jacobi_cg(steps):
        x, r = jnp.zeros_like(b), b
        z = r / s.centre
        p, rz = z, jnp.sum(r * z)
        for _ in range(steps):
            ap = s.mv(p)
            alpha = rz / jnp.sum(p * ap)
            x, r = x + alpha * p, r - alpha * ap
            z = r / s.centre
            rz, rz_old = jnp.sum(r * z), rz
            p = z + (rz / rz_old) * p
        return x

    assert residual(jacobi_cg(15)) > 10 * residual(fj.solve_stencil(s, b, 15))


def dense_hessian(f, x):
    """The dense Hessian of f at the flat x, column by column from one jit-compiled Hessian-vector product.

    Not ``jax.jit(jax.hessian(f))``: with jax 0.10.2 on XLA:CPU (any compiler setting) the jit-compiled
    dense Hessian of the normal term's cost on a 9x12 grid is wrong (asymmetric, with large entries
    where finite differences of the gradient put 0), and so is ``jit(vmap(hvp))`` over the basis, while each
    single product agrees with the op-by-op ``jax.hessian`` (to float rounding). Op by op is right too,
    but compiles every primitive of every shape on its own, far slower than this one program."""
    hvp = jax.jit(lambda v: jax.jvp(jax.grad(f), (x,), (v,))[1])
    return np.stack([np.asarray(hvp(e)) for e in jnp.eye(x.size, dtype=x.dtype)], axis=1)


def test_normal_cost_hessian_matches_autodiff():
    h, w = 6, 7
    rng = np.random.default_rng(6)
    normals = jnp.asarray(rng.normal(size=(h, w, 3)), jnp.float32)
    boundaries = jnp.asarray(rng.uniform(size=(h, w)), jnp.float32)
    rays = intrinsics_for(w, h).rays(h, w)
    regulariser = fj.NormalRegulariser(normals, boundaries, weight=1.0)
    dense = dense_hessian(lambda d: regulariser.unweighted_cost(d.reshape(h, w), rays), jnp.ones(h * w))
    stencil = jax.jit(lambda: regulariser.unweighted_hessian(rays).as_matrix())()
    np.testing.assert_allclose(np.asarray(stencil), np.asarray(dense), rtol=1e-4, atol=1e-4)


def test_tv_majoriser_is_tangent_and_above_the_cost():
    rng = np.random.default_rng(7)
    d = jnp.asarray(rng.uniform(1.0, 2.0, (8, 9)), jnp.float32).at[:, 4:].add(0.5)
    tv = fj.TVRegulariser(1.0)
    s = tv.hessian(d, None)
    g = tv.gradient(d, None)
    for scale in (1e-3, 1e-2, 0.3):
        delta = jnp.asarray(rng.normal(size=d.shape) * scale, jnp.float32)
        bound = tv.cost(d, None) + jnp.sum(g * delta) + 0.5 * jnp.sum(delta * s.mv(delta))
        assert float(tv.cost(d + delta, None)) <= float(bound) + 1e-4
    assert np.linalg.eigvalsh(np.asarray(jax.jit(fj.Stencil.as_matrix)(s))).min() > -1e-3


def test_kde_curvature_matches_autodiff_and_is_bounded():
    cfg = small_config(4, 3, num_bins=16, min_depth=0.5, max_depth=4.0)
    rng = np.random.default_rng(8)
    p = jax.nn.softmax(jnp.asarray(rng.normal(size=(3, 4, 16)) * 2, jnp.float32), -1)
    d = jnp.asarray(rng.uniform(0.6, 3.5, (3, 4)), jnp.float32)
    log_p = jnp.log(p)
    second = jax.jit(
        jax.vmap(jax.vmap(jax.grad(jax.grad(lambda lp, x: -fj.kde_log_pdf(jnp.exp(lp), x, cfg), 1), 1)))
    )(log_p, d)
    curvature = fj.kde_neg_log_pdf_curvature(log_p, d, cfg)
    np.testing.assert_allclose(np.asarray(curvature), np.asarray(second), rtol=1e-3, atol=1e-2)
    assert float(curvature.max()) <= 1.0 / cfg.kde_sigma**2 + 1e-3


class _Laplacian(fj.AbstractCoupling):
    stencil: fj.Stencil

    def gradient(self, y):
        return self.stencil.mv(y)

    def hessian(self, y):
        return self.stencil


@pytest.mark.parametrize("momentum", [0.0, 0.9])
@pytest.mark.parametrize("shape", [(12, 16), (17, 23)])
def test_stencil_newton_finds_the_minimum_of_a_separable_plus_quadratic_cost(shape, momentum):
    # c(y) = sum_i (y_i - t_i)^4 / 4 + (y_i - t_i)^2 / 2 + y^T A y / 2: strictly convex, nonquadratic part.
    rng = np.random.default_rng(9)
    target = jnp.asarray(rng.normal(size=shape), jnp.float32)
    a = random_stencil(shape, seed=10, coupling=50.0)

    def cost(y, args):
        r = y - target
        return jnp.sum(0.25 * r**4 + 0.5 * r**2) + 0.5 * jnp.sum(y * a.mv(y))

    solver = fj.StencilQuasiNewton(
        1e-6, 1e-6, _Laplacian(a), curvature_bounds=(1.0, 100.0), momentum=momentum
    )
    sol = optx.minimise(cost, solver, jnp.zeros(shape), max_steps=50, throw=False)
    grad = jax.grad(cost)(sol.value, None)
    assert float(jnp.abs(grad).max()) < 1e-3 * float(jnp.abs(jax.grad(cost)(jnp.zeros(shape), None)).max())
    assert int(sol.stats["num_steps"]) < 30


def test_extraction_cost_gradient_matches_finite_differences():
    # The Newton extraction reuses the solver's last cost; its derivative must still be dc*/dtheta.
    cfg = small_config(12, 9, num_bins=32)
    k = intrinsics_for(12, 9)
    logits = jnp.asarray(np.random.default_rng(11).normal(size=(9, 12, 32)), jnp.float32)
    normals = jnp.tile(jnp.array([0.0, 0.0, -1.0]), (9, 12, 1))

    def solve(x):
        regulariser = fj.NormalRegulariser(normals, jnp.zeros((9, 12)))
        return fj.extract_depth(jax.nn.softmax(x, -1), k, cfg, regulariser=regulariser)

    # One compiled value_and_grad for the gradient and every difference quotient.
    value_and_grad = jax.jit(jax.value_and_grad(lambda x: solve(x).cost))
    solved = jax.jit(solve)
    grad = value_and_grad(logits)[1]
    base = solved(logits)
    compared = 0
    for i in [(4, 6, 3), (2, 9, 17), (7, 1, 30), (1, 2, 5), (6, 10, 12), (3, 3, 25)]:
        # float32 costs near 270 resolve differences of ~3e-5: the difference quotient is good to ~1e-3.
        ends = [solved(logits.at[i].add(h)) for h in (3e-2, -3e-2)]
        # The envelope theorem holds where the minimiser moves continuously: a perturbed solve that lands
        # in another basin (a jump of the depth map; it happens at some pixels on some CPUs, whose XLA
        # code rounds differently along the solver's path) has no derivative to compare with.
        if (
            not all(bool(e.converged) for e in ends)
            or max(float(jnp.max(jnp.abs(e.depth - base.depth))) for e in ends) > 0.05
        ):
            continue
        fd = (float(ends[0].cost) - float(ends[1].cost)) / 6e-2
        assert abs(fd) > 5e-3
        np.testing.assert_allclose(float(grad[i]), fd, rtol=0.05, atol=1.5e-3)
        compared += 1
    assert compared >= 3, compared


def _multimodal_volume(shape, num_bins, seed):
    """Rays with two or three separated modes each (their KDE terms have concave stretches)."""
    rng = np.random.default_rng(seed)
    logits = rng.normal(scale=0.5, size=shape + (num_bins,))
    for _ in range(3):
        centre = rng.integers(0, num_bins, shape)
        bins = np.arange(num_bins)
        logits += rng.uniform(2, 6, shape)[..., None] * np.exp(-0.5 * ((bins - centre[..., None]) / 1.5) ** 2)
    return jax.nn.softmax(jnp.asarray(logits, jnp.float32), axis=-1)


def test_separable_extraction_ends_each_pixel_at_a_local_minimum_below_its_start():
    # No regulariser: every pixel is its own 1D problem with its own line search (_separable.py).
    cfg = small_config(24, 18, num_bins=48)
    k = intrinsics_for(24, 18)
    probabilities = _multimodal_volume((18, 24), 48, seed=3)
    solver = fj.StencilNewton(rtol=1e-6, atol=1e-6, max_steps=200)
    e = fj.extract_depth(probabilities, k, cfg, regulariser=fj.NoRegulariser(), solver=solver)
    assert bool(e.converged)
    start = fj.argmax_depth(probabilities, cfg)
    log_p = fj.kde_log_pdf(probabilities, e.depth, cfg)
    # Per pixel, not just in sum: no pixel pays for another (there is no coupling to trade against).
    assert bool(jnp.all(log_p >= fj.kde_log_pdf(probabilities, start, cfg) - 1e-5))
    inside = (e.depth > cfg.min_depth) & (e.depth < cfg.max_depth)
    slope = jax.jit(jax.vmap(jax.vmap(jax.grad(lambda p, d: fj.kde_log_pdf(p, d, cfg), argnums=1))))(
        probabilities, e.depth
    )
    assert float(jnp.abs(jnp.where(inside, slope, 0.0)).max()) < 1e-2
    curvature = fj.kde_neg_log_pdf_curvature(jnp.log(probabilities), e.depth, cfg)
    assert bool(jnp.all(jnp.where(inside, curvature, 1.0) > 0))
    assert float(e.cost) == pytest.approx(-float(jnp.sum(log_p)), rel=1e-6)
    # One line search for the whole image shortens every step for the worst pixel: the coupled path,
    # with a zero-weight normal term, takes 26 steps on this volume; the per-pixel searches take 10.
    assert int(e.steps) <= 15


def test_momentum_reaches_the_same_minimum_of_a_convex_extraction():
    # Unimodal rays near the camera (bins closer than the KDE bandwidth): one minimum, whatever the path.
    cfg = small_config(16, 12, num_bins=32)
    k = intrinsics_for(16, 12)
    rng = np.random.default_rng(4)
    mean = 0.6 + 0.1 * rng.uniform(-1, 1, (12, 16))
    probabilities = jax.nn.softmax(-((fj.bin_depths(cfg) - mean[..., None]) ** 2) / (2 * 0.05**2), -1)
    normals = jnp.tile(jnp.array([0.0, 0.0, -1.0]), (12, 16, 1))
    regulariser = fj.NormalRegulariser(normals, jnp.zeros((12, 16)), weight=1e3)
    depths = [
        fj.extract_depth(
            probabilities,
            k,
            cfg,
            regulariser=regulariser,
            solver=fj.StencilNewton(rtol=1e-7, atol=1e-7, max_steps=300, momentum=m),
        )
        for m in (0.0, 0.9)
    ]
    assert all(bool(e.converged) for e in depths)
    np.testing.assert_allclose(depths[0].depth, depths[1].depth, atol=2e-4)
    assert float(depths[1].cost) == pytest.approx(float(depths[0].cost), rel=1e-5, abs=1e-3)


@pytest.mark.parametrize("probability_floor", [1e-12, 1e-3])
def test_kde_log_pdf_and_its_slope_match_the_direct_sum_everywhere(probability_floor):
    # The KDE's fast path (a shift from the bin holding d instead of a max, both sums from one product)
    # against logsumexp written out, with rays at the fusion floor and depths outside the bin range.
    cfg = fj.FusionConfig(probability_floor=probability_floor)
    rng = np.random.default_rng(5)
    logits = rng.normal(scale=4.0, size=(40, cfg.num_bins))
    logits[:5] = -1e3  # most bins at the floor
    logits[:5, rng.integers(0, cfg.num_bins, 5)] = 0.0
    log_p = jnp.log(jnp.maximum(jax.nn.softmax(jnp.asarray(logits, jnp.float32), -1), probability_floor))
    depth = jnp.asarray(
        np.concatenate([[0.02, 0.1, 0.1001, 11.999, 12.0, 13.5, 30.0], rng.uniform(0.1, 12, 33)])
    )

    def direct(lp, d):
        z = (d - fj.bin_depths(cfg)) / cfg.kde_sigma
        return jax.nn.logsumexp(lp - 0.5 * z * z) - jnp.log(cfg.kde_sigma * jnp.sqrt(2 * jnp.pi))

    # Each side compiled whole (jax.jit): op by op, every vmapped primitive is its own compilation.
    fast = jax.jit(jax.vmap(lambda lp, d: kde_log_pdf_from_log(lp, d, cfg)))
    want = jax.jit(jax.vmap(direct))(log_p, depth)
    np.testing.assert_allclose(fast(log_p, depth), want, rtol=1e-5, atol=1e-4)
    slope = jax.jit(jax.vmap(jax.grad(lambda lp, d: kde_log_pdf_from_log(lp, d, cfg), argnums=1)))(
        log_p, depth
    )
    want_slope = jax.jit(jax.vmap(jax.grad(direct, argnums=1)))(log_p, depth)
    # The slope -(d s - t) / (s sigma^2) from two sums: float32 cancellation of ~1e-7 d / sigma^2.
    np.testing.assert_allclose(slope, want_slope, rtol=1e-4, atol=1e-3)  # measured: 8e-5 at most
    # And w.r.t. log p (the derivative of the optimum in the volume goes through it).
    dlp = jax.jit(
        jax.grad(lambda lp: jnp.sum(jax.vmap(lambda a, d: kde_log_pdf_from_log(a, d, cfg))(lp, depth)))
    )
    want_dlp = jax.jit(jax.grad(lambda lp: jnp.sum(jax.vmap(direct)(lp, depth))))
    np.testing.assert_allclose(dlp(log_p), want_dlp(log_p), rtol=1e-4, atol=1e-6)


def _paper_normal_cost(depth, normals, boundaries, rays, weight, threshold=0.4):
    """lambda sum_i m_i <n_i, X_i - X_j>^2 over right and lower pairs, X = d K^-1 u (the paper's eq. 7
    on 3D points): an implementation independent of the regulariser's coefficients."""
    m = (boundaries <= threshold).astype(jnp.float32)
    points = depth[..., None] * rays
    right = jnp.sum(normals[:, :-1] * (points[:, :-1] - points[:, 1:]), axis=-1)
    down = jnp.sum(normals[:-1, :] * (points[:-1, :] - points[1:, :]), axis=-1)
    return weight * (jnp.sum(m[:, :-1] * right**2) + jnp.sum(m[:-1, :] * down**2))


@pytest.mark.parametrize("shape", [(6, 8), (9, 12)])
def test_prepared_normal_term_is_the_normal_term(shape):
    # NormalRegulariser (and its prepare(rays), which precomputes the normal-ray products) against the
    # paper's formula on 3D points: cost, gradient, Hessian, and derivatives in the normals and weight.
    h, w = shape
    rng = np.random.default_rng(6)
    normals = rng.normal(size=(h, w, 3))
    normals = jnp.asarray(normals / np.linalg.norm(normals, axis=-1, keepdims=True), jnp.float32)
    boundaries = jnp.asarray(rng.uniform(size=(h, w)), jnp.float32)
    rays = intrinsics_for(w, h).rays(h, w)
    depth = jnp.asarray(rng.uniform(0.5, 3.0, (h, w)), jnp.float32)
    regulariser = fj.NormalRegulariser(normals, boundaries, weight=37.0)
    prepared = regulariser.prepare(rays)
    # Each side compiled whole (jax.jit): run op by op, every new shape is one more small compilation.
    want_cost = jax.jit(_paper_normal_cost)(depth, normals, boundaries, rays, 37.0)
    want_grad = jax.jit(jax.grad(_paper_normal_cost))(depth, normals, boundaries, rays, 37.0)
    dense = dense_hessian(
        lambda d: _paper_normal_cost(d.reshape(h, w), normals, boundaries, rays, 37.0), depth.ravel()
    )
    for term, r in ((prepared, None), (regulariser, rays)):
        got = jax.jit(
            lambda d, r, t=term: (t.cost(d, r), t.gradient(d, r), jax.grad(t.cost)(d, r), t.hessian(d, r))
        )(depth, r)
        cost, gradient, autodiff, hessian = got
        np.testing.assert_allclose(cost, want_cost, rtol=1e-5)
        np.testing.assert_allclose(gradient, want_grad, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(autodiff, want_grad, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(jax.jit(fj.Stencil.as_matrix)(hessian), dense, rtol=1e-4, atol=1e-3)
    # Its derivative in the normals and the weight flows through the precomputation.
    g = jax.jit(
        jax.grad(
            lambda n, lam: fj.NormalRegulariser(n, boundaries, weight=lam).prepare(rays).cost(depth, None),
            argnums=(0, 1),
        )
    )
    want = jax.jit(
        jax.grad(lambda n, lam: _paper_normal_cost(depth, n, boundaries, rays, lam), argnums=(0, 1))
    )
    for x, y in zip(g(normals, 37.0), want(normals, 37.0), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-4)
