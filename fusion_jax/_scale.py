"""The prior's metric scale, estimated from the evidence a keyframe has fused (empirical Bayes).

A single image fixes depth only up to scale, and a network trained on other scenes and cameras gets the
scale of a new one wrong by tens of percent (on TUM fr1 the expected depth is 1.4-1.6x too far, on an
unseen HoloLens scene 1.4x too near), while the photometric evidence is metric, because the poses are.
So the keyframe's prior is the network's distribution for depth s d,

    q_s(k) = scale_depth_distribution(p_net, s)(k)                    (a shift by log s in log-depth)

(the volume's prior factor is the likelihood model's ``prior_log`` of it, e.g. the calibration's
tempered prior), and t = log s gets a Gaussian prior N(m, sigma^2) (for the first keyframe m = 0,
sigma = ``prior_std``; for the next ones the running estimate of the sequence, below) and the marginal
likelihood of the frames' evidence L(k) = exp(E(k)), E the sum of the fused frames' weighted
log-likelihoods (their parallax weights included) of each ray r:

    J(t) = (eta / N) sum_r log sum_k q_t(k) L_r(k)  -  (t - m)^2 / (2 sigma^2)

The N rays of a keyframe are far from independent (neighbouring patches share pixels, and a pose error
moves all of them), so their mean is weighted by eta, the effective number of independent rays
(``evidence_weight``, fitted on non-TUM data with ``python -m train.calibrate_scale``). A ray whose frames
cannot tell its bins apart (no parallax: E constant along the ray) adds a constant to J, so with no
parallax anywhere the estimate is its prior.

``estimate_prior_scale`` integrates exp(J) on a fixed budget: a grid of ``grid_size`` points over
m +- 4 sigma (at most +- log 4), then ``levels - 1`` finer grids, each centred on the best point of the
last and spanning 4 of its posterior standard deviations (at least one of its spacings); the posterior
on the last grid gives the mean and standard deviation of t (the grid spacing's quadrature variance
added). A grid and not Newton: J is not smooth at the scale of a bin (the shifted prior is split
linearly between two bins, so J ripples with period one bin width), and a quadrature averages over the
ripples where a Newton step would stop in one. The grids' positions
carry no gradient; the weights do, so the mean is differentiable in the prior, the evidence and eta.

Between keyframes the scene and the camera keep their scale, but the network's error also differs from
view to view: t_k = c + u_k, with the sequence's scale c ~ N(0, sigma_0^2) and u_k ~ N(0, sigma_u^2).
Each keyframe's prior is N(c_hat, var_c + sigma_u^2), from the sequence's belief (c_hat, var_c); once
the keyframe is finished, its evidence alone (its posterior divided by its prior, a Gaussian) updates
that belief, so c's belief narrows as the sequence goes on (a conjugate filter, without drift).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._bins import bin_log_width, scale_depth_distribution
from ._config import FusionConfig
from ._likelihood import PAPER_LIKELIHOOD, AbstractLikelihood, PaperLikelihood


class ScaleEstimate(eqx.Module):
    """A Gaussian belief about t = log s, the prior's scale: ``mean`` and ``std`` (nats of log-depth).

    ``factor`` = exp(mean) is the scale the volume uses: depth = factor x the network's depth, so
    where the poses are not metric, 1 / factor is the estimate of metres per pose unit."""

    mean: Float[Array, ""]
    std: Float[Array, ""]

    def __init__(self, mean=0.0, std=0.0):
        self.mean = jnp.asarray(mean, jnp.float32)
        self.std = jnp.asarray(std, jnp.float32)

    @property
    def factor(self) -> Float[Array, ""]:
        return jnp.exp(self.mean)


def _rays(x: Float[Array, "*shape K"], stride: int) -> Float[Array, "N K"]:
    """Every ``stride``-th ray in each image direction of an (H, W, K) volume; every stride^2-th of any
    other (..., K) array."""
    if x.ndim == 3:
        return x[::stride, ::stride].reshape(-1, x.shape[-1])
    return x.reshape(-1, x.shape[-1])[:: stride * stride]


def scale_log_posterior(
    log_scales: Float[ArrayLike, " G"],
    probabilities: Float[ArrayLike, "*shape K"],
    evidence: Float[ArrayLike, "*shape K"],
    prior: ScaleEstimate,
    config: FusionConfig,
    *,
    likelihood: AbstractLikelihood = PAPER_LIKELIHOOD,
    evidence_weight: Float[ArrayLike, ""] | float = 100.0,
) -> Float[Array, " G"]:
    """J(t) of the module docstring at each t in ``log_scales``, up to a constant (all rays used)."""
    p = jnp.asarray(probabilities).reshape(-1, jnp.shape(probabilities)[-1])
    e = jnp.asarray(evidence).reshape(p.shape)
    data = _data_term(p, e, likelihood, config)
    sigma = jnp.maximum(prior.std, 1e-6)
    return _log_posterior(jnp.asarray(log_scales), data, prior.mean, sigma, evidence_weight)


def _log_posterior(ts, data, mean, sigma, weight):
    """J at each t in ``ts``: eta D(t) (``data``, a ``_data_term``) plus the log of the prior N(mean,
    sigma^2) on t, up to a constant."""
    return weight * data(ts) - 0.5 * jnp.square((ts - mean) / sigma)


def _data_term(p, e, likelihood, config):
    """t -> D(t) = mean over rays of log sum_k q_t(k) L(k) (up to a constant), for a vector of t.

    For the paper's prior (q_t the shifted network distribution itself) through a table of shifts,
    computed once for every t: scale_depth_distribution moves bin i's mass to clip(i + s), s = t / Delta
    bins, split linearly between its two neighbours, so with s = j + f (j an integer, 0 <= f < 1)

        sum_k q_t(k) L(k) = (1 - f) C(j) + f C(j + 1),   C(j) = sum_i p(i) L(clip(i + j, 0, K - 1)),

    and the K x K shift matrix is never built per t (12 ms a frame on the 2-core machine for the 33
    points of ``estimate_prior_scale``'s grids; the table costs 2-3 ms). The paper prior's floor at
    ``config.probability_floor`` phi enters as phi sum_k L(k), which keeps each ray's term above
    log phi as the floored q does. Other likelihood models (e.g. the calibration's tempered prior) are
    evaluated point by point."""
    # The evidence's own per-ray constant does not depend on t: remove it for a safe exponential.
    e = e - jax.lax.stop_gradient(jnp.max(e, axis=-1, keepdims=True))
    delta = bin_log_width(config)
    if isinstance(likelihood, PaperLikelihood):
        table, total = _shift_table(p, jnp.exp(e))
        k = p.shape[-1]

        def paper(ts):
            s = ts / delta
            j = jnp.floor(s)
            f = s - j
            # Shifts past +-K pile every bin's mass into an end bin: the table's ends hold those.
            lo = jnp.clip(j.astype(jnp.int32) + k, 0, 2 * k)
            hi = jnp.clip(lo + 1, 0, 2 * k)
            mixed = (1.0 - f) * table[:, lo] + f * table[:, hi] + config.probability_floor * total
            return jnp.mean(jnp.log(mixed), axis=0)

        return paper

    def one(t):
        log_q = likelihood.prior_log(scale_depth_distribution(p, jnp.exp(t), config), config)
        return jnp.mean(jax.scipy.special.logsumexp(log_q + e, axis=-1))

    return lambda ts: jax.lax.map(one, ts)


def _shift_table(p, likelihood):
    """(C, sum_k L): C(j) = sum_i p(i) L(clip(i + j, 0, K - 1)) per ray for j = -K..K, column j + K.
    As K shifted slices of the edge-padded L, summed in one pass (a gather of (rays, 2K + 1, K) indices
    ran 3x slower)."""
    k = p.shape[-1]
    padded = jnp.concatenate(
        [jnp.repeat(likelihood[:, :1], k, axis=1), likelihood, jnp.repeat(likelihood[:, -1:], k, axis=1)],
        axis=1,
    )
    width = 2 * k + 1
    table = sum(p[:, i, None] * padded[:, i : i + width] for i in range(k))
    return table, jnp.sum(likelihood, axis=-1, keepdims=True)


def _moments(ts, log_post):
    w = jax.nn.softmax(log_post)
    mean = jnp.sum(w * ts)
    return mean, jnp.sum(w * jnp.square(ts - mean))


def estimate_prior_scale(
    probabilities: Float[ArrayLike, "*shape K"],
    evidence: Float[ArrayLike, "*shape K"],
    prior: ScaleEstimate,
    config: FusionConfig,
    *,
    likelihood: AbstractLikelihood = PAPER_LIKELIHOOD,
    evidence_weight: Float[ArrayLike, ""] | float = 100.0,
    grid_size: int = 11,
    levels: int = 3,
    ray_stride: int = 6,
) -> ScaleEstimate:
    """The posterior mean and std of t = log s (module docstring) for one keyframe.

    probabilities: the network's distribution p_net (..., K), before its scale; evidence: E(k), the sum
    of the frames' weighted log-likelihoods (any per-ray constant); prior: N(m, sigma^2) on t;
    likelihood: the model whose ``prior_log`` turns p_net into q; ``ray_stride``: every stride-th ray
    in each direction of an (H, W, K) volume enters the mean (the estimate is a mean over thousands of
    correlated rays: a 6x6 subsample, 1344 rays at 256x192, changes it little and costs 1/36). With the
    paper's q the data term's table of shifts is built once for the three grids (``_data_term``);
    another q is evaluated point by point (``lax.map``: a (grid, rays, K) batch falls out of the CPU's
    caches and ran 2-4x slower on the 2-core machine). Pure: jit, vmap and grad work."""
    p = _rays(jnp.asarray(probabilities, jnp.float32), ray_stride)
    e = _rays(jnp.asarray(evidence, jnp.float32), ray_stride)
    m, sigma = prior.mean, jnp.maximum(prior.std, 1e-6)
    delta = bin_log_width(config)
    half = jax.lax.stop_gradient(jnp.clip(4.0 * sigma, delta, jnp.log(4.0)))
    unit = jnp.linspace(-1.0, 1.0, grid_size)

    data = _data_term(p, e, likelihood, config)

    def log_post(ts):
        return _log_posterior(ts, data, m, sigma, evidence_weight)

    # Each grid is centred on the best point of the last and spans 4 of its posterior standard
    # deviations (at least one of its spacings): the spacing shrinks 5x or more per level.
    ts = jax.lax.stop_gradient(m) + half * unit
    for _ in range(levels - 1):
        j = log_post(ts)
        _, var = _moments(ts, j)
        spacing = ts[1] - ts[0]
        centre = ts[jnp.argmax(j)]
        half = jax.lax.stop_gradient(jnp.clip(4.0 * jnp.sqrt(var), spacing, half))
        ts = jax.lax.stop_gradient(centre + half * unit)
    mean, var = _moments(ts, log_post(ts))
    # The grid resolves t only to its spacing: its quadrature variance keeps the std honest.
    spacing = ts[1] - ts[0]
    return ScaleEstimate(mean, jnp.sqrt(var + jnp.square(spacing) / 12.0))


def _evidence_alone(prior: ScaleEstimate, posterior: ScaleEstimate) -> tuple[Array, Array]:
    """(mean, precision) of the Gaussian evidence that turned ``prior`` into ``posterior`` (division of
    Gaussians); no evidence (precision 0) where the posterior is not narrower than the prior."""
    p_post = 1.0 / jnp.square(jnp.maximum(posterior.std, 1e-6))
    p_prior = 1.0 / jnp.square(jnp.maximum(prior.std, 1e-6))
    precision = jnp.maximum(p_post - p_prior, 0.0)
    mean = (posterior.mean * p_post - prior.mean * p_prior) / jnp.maximum(precision, 1e-12)
    return jnp.where(precision > 0, mean, prior.mean), precision


# ScaleAdaptation.evidence: the volume's own frame evidence, or the paper's untempered -SSD / T.
EVIDENCE_MODELS = ("volume", "paper")


class AbstractScaleModel(eqx.Module):
    """How a keyframe's prior gets its scale. The sequence has a belief about its scale (``initial``
    before any keyframe, ``update_sequence`` after each); a keyframe's prior on its t = log s is
    ``keyframe_prior`` of it, and ``estimate`` its posterior after the keyframe's evidence."""

    @abc.abstractmethod
    def initial(self) -> ScaleEstimate: ...

    @abc.abstractmethod
    def keyframe_prior(self, sequence: ScaleEstimate) -> ScaleEstimate: ...

    @abc.abstractmethod
    def update_sequence(
        self, sequence: ScaleEstimate, prior: ScaleEstimate, posterior: ScaleEstimate
    ) -> ScaleEstimate: ...

    @abc.abstractmethod
    def estimate(
        self,
        probabilities: Float[Array, "*shape K"],
        evidence: Float[Array, "*shape K"],
        prior: ScaleEstimate,
        config: FusionConfig,
    ) -> ScaleEstimate: ...

    @property
    def adapts(self) -> bool:
        """False when the scale is fixed: the mapper then never rebuilds the prior."""
        return True

    @property
    def reads_paper_evidence(self) -> bool:
        """True when ``estimate`` reads the frames' untempered -SSD / T (the mapper keeps their sum
        apart, ``KeyframeState.scale_evidence``), False when it reads the volume's own evidence."""
        return False


class FixedScale(AbstractScaleModel):
    """The paper's prior: the network's scale as it is (s = 1, no estimate)."""

    def initial(self):
        return ScaleEstimate(0.0, 0.0)

    def keyframe_prior(self, sequence):
        return sequence

    def update_sequence(self, sequence, prior, posterior):
        return sequence

    def estimate(self, probabilities, evidence, prior, config):
        return prior

    @property
    def adapts(self) -> bool:
        return False


class ScaleAdaptation(AbstractScaleModel):
    """The scale-adaptive prior (module docstring): a sequence scale c ~ N(0, ``prior_std``^2) that a
    camera and a scene keep, and each keyframe's t = c + u, u ~ N(0, ``keyframe_std``^2) (the network's
    error differs from view to view); ``evidence_weight`` is eta. The sequence's belief about c gathers
    every finished keyframe's evidence (a conjugate Gaussian update with the keyframe's evidence alone,
    ``update_sequence``), so it settles as the sequence goes on instead of drifting.

    ``evidence``: which sum of the frames' log-likelihoods E the estimate reads. "volume": the one the
    volume fuses (the keyframe's likelihood model: with a calibration, tempered, outlier-robust and
    discounted frame by frame, w (n + 1)^-beta); "paper": every frame's untempered -SSD / T, each frame
    counted fully. A calibration that discounts later frames steeply (fitted for the NLL of correlated
    frames' depth evidence) hears little from the frames with the widest baselines, which tell the
    scale most; the scale estimate has its own weight eta for the frames' correlation instead.
    ``python -m train.calibrate_scale`` fits eta for both and keeps the better on non-TUM data.

    Float leaves (a fit never recompiles); ``grid_size``, ``levels``, ``ray_stride`` and ``evidence``
    are static."""

    prior_std: Float[Array, ""]
    keyframe_std: Float[Array, ""]
    evidence_weight: Float[Array, ""]
    grid_size: int = eqx.field(static=True)
    levels: int = eqx.field(static=True)
    ray_stride: int = eqx.field(static=True)
    evidence: str = eqx.field(static=True)

    def __init__(
        self,
        prior_std=0.3,
        keyframe_std=0.2,
        evidence_weight=10.0,
        grid_size=11,
        levels=3,
        ray_stride=6,
        evidence="volume",
    ):
        if evidence not in EVIDENCE_MODELS:
            raise ValueError(
                f"ScaleAdaptation.evidence: one of {', '.join(EVIDENCE_MODELS)}, got {evidence!r}"
            )
        self.prior_std = jnp.asarray(prior_std, jnp.float32)
        self.keyframe_std = jnp.asarray(keyframe_std, jnp.float32)
        self.evidence_weight = jnp.asarray(evidence_weight, jnp.float32)
        self.grid_size = int(grid_size)
        self.levels = int(levels)
        self.ray_stride = int(ray_stride)
        self.evidence = str(evidence)

    @property
    def reads_paper_evidence(self) -> bool:
        return self.evidence == "paper"

    def initial(self):
        return ScaleEstimate(0.0, self.prior_std)

    def keyframe_prior(self, sequence):
        return ScaleEstimate(
            sequence.mean, jnp.sqrt(jnp.square(sequence.std) + jnp.square(self.keyframe_std))
        )

    def update_sequence(self, sequence, prior, posterior):
        # The keyframe's evidence alone, about t = c + u: for c it is N(mean, 1/precision + keyframe_std^2).
        mean, precision = _evidence_alone(prior, posterior)
        var = 1.0 / jnp.maximum(precision, 1e-12) + jnp.square(self.keyframe_std)
        p_c = 1.0 / jnp.square(jnp.maximum(sequence.std, 1e-6))
        p_e = jnp.where(precision > 0, 1.0 / var, 0.0)
        return ScaleEstimate((sequence.mean * p_c + mean * p_e) / (p_c + p_e), 1.0 / jnp.sqrt(p_c + p_e))

    def estimate(self, probabilities, evidence, prior, config):
        # q_t is the network's own distribution at scale e^t, not the tempered prior the volume uses:
        # a prior flattened to cover scale errors puts mass on near bins that low-parallax evidence
        # rules out, while it cannot rule out far ones (their parallax vanishes), and that one-sided
        # penalty pulls the estimate farther the flatter q is (see train/calibrate_scale.py).
        return estimate_prior_scale(
            probabilities,
            evidence,
            prior,
            config,
            likelihood=PAPER_LIKELIHOOD,
            evidence_weight=self.evidence_weight,
            grid_size=self.grid_size,
            levels=self.levels,
            ray_stride=self.ray_stride,
        )

    def to_dict(self) -> dict[str, float | str]:
        return {
            "prior_std": float(self.prior_std),
            "keyframe_std": float(self.keyframe_std),
            "evidence_weight": float(self.evidence_weight),
            "evidence": self.evidence,
        }

    @classmethod
    def from_dict(cls, values: dict) -> ScaleAdaptation:
        """The inverse of ``to_dict`` (a checkpoint's metadata); ValueError on an unknown or bad value."""
        known = {"prior_std", "keyframe_std", "evidence_weight", "evidence"}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown scale-adaptation fields: {', '.join(sorted(unknown))}")
        values = dict(values)
        # A checkpoint fitted before the field existed read the volume's evidence.
        evidence = values.pop("evidence", "volume")
        if evidence not in EVIDENCE_MODELS:
            raise ValueError(
                f"scale adaptation evidence must be one of {', '.join(EVIDENCE_MODELS)}, got {evidence!r}"
            )
        for k, v in values.items():
            if not float(v) > 0:
                raise ValueError(f"scale adaptation {k} must be > 0, got {v}")
        return cls(**{k: float(v) for k, v in values.items()}, evidence=evidence)


FIXED_SCALE = FixedScale()  # the mapper's default

__all__ = [
    "AbstractScaleModel",
    "FixedScale",
    "ScaleAdaptation",
    "ScaleEstimate",
    "estimate_prior_scale",
    "scale_log_posterior",
]
