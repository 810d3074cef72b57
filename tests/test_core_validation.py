"""Validation at the public API boundary: one ValueError naming the argument, and no NaN in a volume.

Concrete (eager) arguments are checked; under a transformation the checks cannot see values, so the
numerics themselves keep a volume a distribution (a NaN pixel is left out of the normalisation).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

import fusion_jax as fj

CFG = fj.FusionConfig(width=16, height=12)
K = fj.Intrinsics(14.0, 14.0, 7.5, 5.5)
IMG = np.random.default_rng(0).uniform(size=(12, 16, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def state():
    return fj.init_keyframe(IMG, np.eye(4), fj.uniform_prior(CFG), CFG)


def _with(array, index, value):
    out = np.array(array)
    out[index] = value
    return out


def _pose(fn):
    m = np.eye(4)
    fn(m)
    return m


UNIFORM = fj.uniform_prior(CFG)
BAD_CALLS = {
    "image NaN pixel": (
        lambda s: fj.add_frame(s, _with(IMG, (3, 4, 1), np.nan), np.eye(4), K, CFG),
        "image: contains non-finite values",
    ),
    "image inf pixel": (
        lambda s: fj.init_keyframe(_with(IMG, (0, 0, 0), np.inf), np.eye(4), UNIFORM, CFG),
        "image: contains non-finite",
    ),
    "image wrong size": (lambda s: fj.add_frame(s, IMG[:, :8], np.eye(4), K, CFG), "image: got shape"),
    "pose R scaled by 2": (
        lambda s: fj.add_frame(
            s, IMG, _pose(lambda m: m.__setitem__((slice(0, 3), slice(0, 3)), 2 * np.eye(3))), K, CFG
        ),
        "world_from_camera is not rigid",
    ),
    "pose last row 0 0 0 2": (
        lambda s: fj.add_frame(s, IMG, _pose(lambda m: m.__setitem__((3, 3), 2.0)), K, CFG),
        "world_from_camera's last row must be 0 0 0 1",
    ),
    "pose reflection": (
        lambda s: fj.add_frame(s, IMG, np.diag([1.0, 1.0, -1.0, 1.0]), K, CFG),
        "det R = -1",
    ),
    "pose NaN": (
        lambda s: fj.add_frame(s, IMG, _with(np.eye(4), (0, 3), np.nan), K, CFG),
        "world_from_camera: contains non-finite values",
    ),
    "SE3 quaternion norm 1e-8": (
        lambda s: fj.add_frame(s, IMG, jaxlie.SE3(jnp.array([1e-8, 0, 0, 0, 0, 0, 0.0])), K, CFG),
        "quaternion norm is 1e-08",
    ),
    "Intrinsics fx NaN": (lambda s: fj.Intrinsics(np.nan, 14.0, 7.5, 5.5), "Intrinsics.fx must be finite"),
    "Intrinsics fx 0": (lambda s: fj.Intrinsics(0.0, 14.0, 7.5, 5.5), "Intrinsics.fx must be > 0"),
    "Intrinsics fy negative": (lambda s: fj.Intrinsics(14.0, -1.0, 7.5, 5.5), "Intrinsics.fy must be > 0"),
    "Intrinsics cx inf": (lambda s: fj.Intrinsics(14.0, 14.0, np.inf, 5.5), "Intrinsics.cx must be finite"),
    "prior NaN probability": (
        lambda s: fj.Prior(
            _with(UNIFORM.probabilities, (0, 0, 0), np.nan), UNIFORM.normals, UNIFORM.boundaries
        ),
        "prior.probabilities: contains non-finite",
    ),
    "prior negative probability": (
        lambda s: fj.Prior(
            _with(UNIFORM.probabilities, (0, 0, 0), -0.1), UNIFORM.normals, UNIFORM.boundaries
        ),
        "prior.probabilities: has negative values",
    ),
    "prior all-zero ray": (
        lambda s: fj.Prior(_with(UNIFORM.probabilities, (2, 3), 0.0), UNIFORM.normals, UNIFORM.boundaries),
        "1 rays sum to 0 (e.g. pixel x=3, y=2)",
    ),
    "prior NaN normals": (
        lambda s: fj.Prior(
            UNIFORM.probabilities, _with(UNIFORM.normals, (1, 1, 0), np.nan), UNIFORM.boundaries
        ),
        "prior.normals: contains non-finite",
    ),
    "state of another config": (
        lambda s: fj.add_frame(
            s, np.zeros((24, 32, 3), np.float32), np.eye(4), K, fj.FusionConfig(width=32, height=24)
        ),
        "state: its volume is (12, 16, 64)",
    ),
    "extract with another config": (
        lambda s: fj.extract_depth(
            s.probabilities, K, fj.FusionConfig(width=32, height=24), regulariser=fj.NoRegulariser()
        ),
        "probabilities: got shape (12, 16, 64), need (24, 32, 64)",
    ),
    "regulariser of another shape": (
        lambda s: fj.extract_depth(
            s.probabilities,
            K,
            CFG,
            regulariser=fj.NormalRegulariser(np.zeros((12, 15, 3)), np.zeros((12, 15))),
        ),
        "regulariser.normals: got shape (12, 15, 3), need (12, 16, 3)",
    ),
    "regulariser NaN normals": (
        lambda s: fj.NormalRegulariser(_with(UNIFORM.normals, (1, 1, 0), np.nan), UNIFORM.boundaries),
        "normals: contains non-finite",
    ),
    "regulariser not a regulariser": (
        lambda s: fj.extract_depth(s.probabilities, K, CFG, regulariser="normals"),
        "regulariser: need a fusion_jax.AbstractRegulariser, got 'normals'",
    ),
    "solver not a solver": (
        lambda s: fj.extract_depth(s.probabilities, K, CFG, regulariser=fj.NoRegulariser(), solver="gd"),
        "solver: need a fusion_jax.AbstractExtractionSolver, got 'gd'",
    ),
    "previous of another config": (
        lambda s: fj.init_keyframe(
            np.zeros((24, 32, 3), np.float32),
            np.eye(4),
            fj.uniform_prior(fj.FusionConfig(width=32, height=24)),
            fj.FusionConfig(width=32, height=24),
            previous=s,
            intrinsics=K,
        ),
        "previous: its volume",
    ),
    "extract_depth NaN volume": (
        lambda s: fj.extract_depth(
            _with(s.probabilities, (0, 0, 0), np.nan),
            K,
            CFG,
            regulariser=fj.NormalRegulariser.from_prior(UNIFORM),
        ),
        "probabilities: contains non-finite",
    ),
    "reconstruct poses count": (
        lambda s: fj.reconstruct(np.stack([IMG] * 3), np.stack([np.eye(4)] * 2), K, lambda i: UNIFORM, CFG),
        "poses: got shape (2, 4, 4), need (3, 4, 4)",
    ),
    "intrinsics not an Intrinsics": (
        lambda s: fj.add_frame(s, IMG, np.eye(4), np.eye(3), CFG),
        "intrinsics: need a fusion_jax.Intrinsics, got ndarray",
    ),
}


@pytest.fixture
def refused(request):
    """The exception a wrong argument raises: our one-line ValueError. Under the suite's runtime type
    checking (jaxtyping + beartype) a wrong *type* may be refused first with a TypeError, which would pass
    with our own check deleted: so ``make test`` also runs this module uninstrumented
    (``test_validation_uninstrumented``), where only the ValueError counts."""
    if request.config.getoption("--jaxtyping-packages", default=None):
        return (ValueError, TypeError)
    return ValueError


def _one_line_value_error(e, needle: str, *, first: bool = False) -> None:
    """Ours: a ValueError on one line holding ``needle`` (``first``: starting with it)."""
    message = str(e.value)
    if isinstance(e.value, ValueError):
        assert (message.startswith(needle) if first else needle in message) and "\n" not in message, message


@pytest.mark.parametrize("case", sorted(BAD_CALLS))
def test_bad_input_is_one_value_error_naming_it(case, state, refused):
    call, needle = BAD_CALLS[case]
    with pytest.raises(refused) as e:
        call(state)
    _one_line_value_error(e, needle)


@pytest.mark.parametrize(
    "field, value",
    [
        ("kde_sigma", 0.0),
        ("photometric_temperature", float("nan")),
        ("probability_floor", -1e-12),
        ("keyframe_inlier_fraction", -0.1),
        ("inlier_ssd", float("nan")),
        ("num_bins", 64.0),
    ],
)
def test_config_weights_must_be_finite_and_non_negative(field, value, refused):
    with pytest.raises(refused) as e:
        fj.FusionConfig(**{field: value})
    _one_line_value_error(e, field, first=True)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: fj.NormalRegulariser(UNIFORM.normals, UNIFORM.boundaries, weight=float("nan")), "weight"),
        (lambda: fj.NormalRegulariser(UNIFORM.normals, UNIFORM.boundaries, weight=-1.0), "weight"),
        (lambda: fj.NormalRegulariser(UNIFORM.normals, UNIFORM.boundaries, weight=True), "weight"),
        (lambda: fj.NormalRegulariser(UNIFORM.normals, UNIFORM.boundaries, threshold=1.5), "threshold"),
        (lambda: fj.TVRegulariser(float("inf")), "weight"),
        (lambda: fj.TVRegulariser(np.ones(2)), "weight"),
        (lambda: fj.StencilNewton(rtol=0.0), "rtol"),
        (lambda: fj.StencilNewton(max_steps=-1), "max_steps"),
        (lambda: fj.HierarchicalLBFGS(polish_steps=2.0), "polish_steps"),
        (lambda: fj.PaperGD(steps=-1), "steps"),
        (lambda: fj.PaperGD(step=float("nan")), "step"),
    ],
)
def test_extraction_weights_and_budgets_are_checked(make, field, refused):
    """The regularisers' weights and the solvers' tolerances and budgets: one ValueError naming the field."""
    with pytest.raises(refused) as e:
        make()
    _one_line_value_error(e, f"{field}:", first=True)


def test_traced_weights_are_not_checked_and_stay_leaves():
    """Under jit and vmap a weight is a tracer (its value cannot be checked); it stays an array leaf."""
    w = jax.jit(lambda lam: fj.TVRegulariser(lam).weight)(5.0)
    assert float(w) == 5.0
    costs = jax.vmap(lambda lam: fj.TVRegulariser(lam).cost(jnp.ones((3, 4)), None))(jnp.arange(3.0))
    assert costs.shape == (3,)
    assert eqx.is_array(fj.NormalRegulariser.from_prior(UNIFORM, weight=10.0).weight)


def test_rigid_pose_tolerance_admits_rounded_poses(state):
    # A rotation written with 6 decimals (as TUM files are) is rigid enough.
    a = np.deg2rad(10.0)
    m = np.eye(4)
    m[:3, :3] = np.round([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], 6)
    assert np.all(np.isfinite(np.asarray(fj.add_frame(state, IMG, m, K, CFG).probabilities)))


def test_nan_pixel_under_jit_leaves_the_volume_a_distribution(state):
    # Under jit the eager check cannot see values: the normalisation leaves the pixel out instead.
    bad = _with(IMG, (3, 4, 1), np.nan)
    pose = _pose(lambda m: m.__setitem__((0, 3), -0.05))
    p = jax.jit(lambda image: fj.add_frame(state, image, pose, K, CFG).probabilities)(bad)
    p = np.asarray(p)
    assert np.all(np.isfinite(p)) and np.allclose(p.sum(-1), 1.0, atol=1e-5)
    clean = np.asarray(fj.add_frame(state, _with(IMG, (3, 4, 1), IMG.mean()), pose, K, CFG).probabilities)
    # Pixels whose 3x3 patches never see the bad pixel are nearly unchanged (the mean/std shift a little).
    assert np.abs(p - clean)[8:, 10:].max() < 0.05


def test_nan_likelihood_is_no_information():
    p = jnp.full((2, 3, 4), 0.25)
    out = fj.fuse_log_likelihood(
        p, jnp.full((2, 3, 4), jnp.nan), fj.FusionConfig(num_bins=4, width=3, height=2)
    )
    np.testing.assert_allclose(np.asarray(out), 0.25, atol=1e-6)
