"""Where each keyframe's prior comes from: the trained network, a constant histogram, or nothing (uniform)."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp

import fusion_jax as fj
from fusion_jax.data import DataError


class PriorSource:
    """``source(image, intrinsics) -> Prior``; ``name`` says which in the tables and metrics.json."""

    name: str = "uniform"
    # The normal-term weight that suits this source's normals (None: keep the config's, the paper's 1e7).
    lambda_normal: float | None = None
    # The likelihood model: the paper's, or the fitted calibration of `python -m train.calibrate_fusion`.
    calibration: fj.AbstractLikelihood = fj.PaperLikelihood()
    calibration_name: str = "paper"
    # The prior's scale: fixed (the paper's), or adapted to the sequence (`python -m train.calibrate_scale`).
    scale_model: fj.AbstractScaleModel = fj.FixedScale()
    scale_name: str = "fixed"
    # The normal term's extraction at ``lambda_normal``: to convergence, or the stopping rule fitted with
    # lambda (`python -m train.calibrate_extraction`, ``PriorNetwork.extraction_solver``).
    extraction_solver: fj.AbstractExtractionSolver = fj.StencilNewton()

    def __init__(self, config: fj.FusionConfig):
        self.config = config

    def __call__(self, image, intrinsics: fj.Intrinsics) -> fj.Prior:
        return fj.uniform_prior(self.config)

    def constant(self, prior: fj.Prior) -> fj.Prior | None:
        """The constant-distribution baseline with ``prior``'s normals and boundaries (None: no histogram)."""
        return None


class NetworkPriorSource(PriorSource):
    """A trained PriorNetwork checkpoint (None: the shipped default)."""

    def __init__(self, config: fj.FusionConfig, checkpoint: str | Path | None = None):
        super().__init__(config)
        from fusion_jax.network import DEFAULT_CHECKPOINT, CheckpointError, PriorNetwork

        try:
            self.network = PriorNetwork.from_checkpoint(checkpoint)
            self.network.check_config(config)
        except CheckpointError as e:
            raise DataError(str(e)) from None
        meta = self.network.metadata
        self.name = f"network:{meta.get('backbone', '?')}:{Path(checkpoint or DEFAULT_CHECKPOINT).name}"
        self.histogram = jnp.asarray(self.network.mean_distribution)
        if "lambda_normal" in meta:  # written by `python -m train.calibrate`
            self.lambda_normal = float(meta["lambda_normal"])
        try:  # written by `python -m train.calibrate_fusion`
            self.calibration = self.network.likelihood
        except (TypeError, ValueError) as e:
            raise DataError(f"{self.name}: bad fusion_calibration in the checkpoint ({e})") from None
        if "fusion_calibration" in meta:
            self.calibration_name = f"fitted ({meta['fusion_calibration'].get('model', '?')})"
        try:  # written by `python -m train.calibrate_scale`
            self.scale_model = self.network.scale_model
        except (TypeError, ValueError) as e:
            raise DataError(f"{self.name}: bad scale_adaptation in the checkpoint ({e})") from None
        try:  # written by `python -m train.calibrate_extraction`
            self.extraction_solver = self.network.extraction_solver
        except ValueError as e:
            raise DataError(f"{self.name}: {e}") from None
        if "scale_adaptation" in meta:
            self.scale_name = "adaptive (" + ", ".join(
                f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                for k, v in self.scale_model.to_dict().items()
            ) + ")"

    def __call__(self, image, intrinsics: fj.Intrinsics) -> fj.Prior:
        return self.network.predict(image, intrinsics)

    def constant(self, prior: fj.Prior) -> fj.Prior:
        p = fj.constant_prior(self.histogram, self.config).probabilities
        return fj.Prior(p, prior.normals, prior.boundaries)


def solver_name(solver: fj.AbstractExtractionSolver) -> str:
    """How a table names an extraction solver: the fitted early stop says it is one."""
    if isinstance(solver, fj.StencilNewton) and solver.early_stop:
        return f"StencilNewton stopped at the fitted budget of {solver.max_steps} steps"
    if isinstance(solver, fj.StencilNewton):
        return f"StencilNewton to convergence (at most {solver.max_steps} steps)"
    return type(solver).__name__


def make_prior_source(kind: str, config: fj.FusionConfig, checkpoint: str | None = None) -> PriorSource:
    """``kind`` is "network" (a checkpoint; default the shipped one) or "uniform" (photometric only)."""
    if kind == "network":
        return NetworkPriorSource(config, checkpoint)
    if kind == "uniform":
        return PriorSource(config)
    raise DataError(f"unknown prior {kind!r}; known: network, uniform")
