"""PriorNetwork: a trained DepthPriorNet plus its metadata, predicting a ``fusion_jax.Prior`` per image."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._bins import scale_depth_distribution
from .._calibration import FusionCalibration
from .._camera import Intrinsics
from .._config import FusionConfig
from .._likelihood import AbstractLikelihood, PaperLikelihood
from .._prior import Prior, constant_prior
from .._regularisers import NormalRegulariser
from .._scale import AbstractScaleModel, FixedScale, ScaleAdaptation
from .._solvers import StencilNewton
from ._checkpoint import Checkpoint, CheckpointError, load_checkpoint
from ._model import DepthPriorNet

ASSETS = Path(__file__).resolve().parent.parent / "assets"
DEFAULT_CHECKPOINT = ASSETS / "prior_efficientnet_lite0.msgpack"
_FIT_RECORDS = ("model", "fit", "warp_fit")


class PriorNetwork:
    """A DepthPriorNet with trained variables; ``predict(image)`` gives the keyframe Prior."""

    def __init__(self, checkpoint: Checkpoint):
        meta = checkpoint.metadata
        self.metadata = meta
        self.model = DepthPriorNet(
            backbone=meta["backbone"],
            num_bins=int(meta["num_bins"]),
            bottleneck_features=int(meta["bottleneck_features"]),
            decoder_features=tuple(int(f) for f in meta["decoder_features"]),
        )
        # device_put, not jnp.asarray per leaf: on jax 0.10 asarray of a NumPy array compiles a small
        # program per distinct shape (59 for EfficientNet-Lite0: 1.25 s of every process that loads the
        # checkpoint, against 0.06 s; scratch timing at c0b9e91, 2-core machine). Same values and dtypes.
        self.variables = jax.device_put(checkpoint.variables)
        self._apply = jax.jit(lambda v, x: self.model.apply(v, x, train=False))

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike | None = None) -> PriorNetwork:
        """Load a checkpoint file; None = the shipped default in fusion_jax/assets/."""
        path = Path(DEFAULT_CHECKPOINT if path is None else path)
        net = cls(load_checkpoint(path))
        net.metadata = net.metadata | {"file": str(path)}
        return net

    @property
    def config(self) -> FusionConfig:
        """The FusionConfig (bins, depth range, resolution) the network was trained for."""
        m = self.metadata
        return FusionConfig(
            num_bins=int(m["num_bins"]),
            min_depth=float(m["min_depth"]),
            max_depth=float(m["max_depth"]),
            width=int(m["width"]),
            height=int(m["height"]),
        )

    def check_config(self, config: FusionConfig) -> None:
        """Raise CheckpointError if ``config``'s bins or depth range differ from the network's."""
        mine = self.config
        for k in ("num_bins", "min_depth", "max_depth"):
            if not np.isclose(getattr(config, k), getattr(mine, k)):
                raise CheckpointError(
                    f"network was trained with {k}={getattr(mine, k)}, config has {getattr(config, k)}"
                )

    @property
    def mean_distribution(self) -> Float[np.ndarray, " K"]:
        """The training set's mean depth-bin histogram (for ``constant_prior``)."""
        return np.asarray(self.metadata["mean_bin_histogram"], np.float32)

    def constant_prior(self, config: FusionConfig | None = None) -> Prior:
        """The constant-prior baseline: the training histogram at every pixel."""
        return constant_prior(jnp.asarray(self.mean_distribution), config or self.config)

    def outputs(self, images: Float[ArrayLike, "B H W 3"]) -> dict[str, Array]:
        """Raw network outputs for a batch of RGB [0, 1] images."""
        return self._apply(self.variables, jnp.asarray(images, jnp.float32))

    @property
    def fusion_calibration(self) -> FusionCalibration | None:
        """The likelihood calibration ``python -m train.calibrate_fusion`` stored in the metadata (None: it
        has none, the paper's model applies). ValueError on an unknown or out-of-range value."""
        stored = self.metadata.get("fusion_calibration")
        if stored is None:
            return None
        # The fit's records stored beside the values.
        return FusionCalibration.from_dict({k: v for k, v in stored.items() if k not in _FIT_RECORDS})

    @property
    def likelihood(self) -> AbstractLikelihood:
        """The likelihood model for this network's volumes: its fitted ``fusion_calibration``, or
        ``PaperLikelihood()`` for a checkpoint without one."""
        fitted = self.fusion_calibration
        return PaperLikelihood() if fitted is None else fitted

    @property
    def scale_model(self) -> AbstractScaleModel:
        """The scale model of this network's prior: the ``ScaleAdaptation`` that
        ``python -m train.calibrate_scale`` fitted and stored (``scale_adaptation`` in the metadata), or
        ``FixedScale()`` for a checkpoint without one. ValueError on an unknown or out-of-range value."""
        stored = self.metadata.get("scale_adaptation")
        if stored is None:
            return FixedScale()
        return ScaleAdaptation.from_dict({k: v for k, v in stored.items() if k not in _FIT_RECORDS})

    @property
    def lambda_normal(self) -> float:
        """The normal term's weight for this network's normals (``python -m train.calibrate`` or
        ``python -m train.calibrate_extraction``; the paper's 1e7 for a checkpoint without one)."""
        return float(self.metadata.get("lambda_normal", NormalRegulariser.paper_weight))

    @property
    def extraction_solver(self) -> StencilNewton:
        """The solver of the normal term's extraction at ``lambda_normal``: the stopping rule that
        ``python -m train.calibrate_extraction`` fitted together with lambda (``extraction`` in the
        metadata), ``StencilNewton(max_steps=..., cg_steps=..., rtol=..., early_stop=...)`` (a rule
        without ``cg_steps`` was fitted at the default); ``StencilNewton()`` (to
        convergence) for a checkpoint without one. A rule fitted at another lambda than the checkpoint's
        ``lambda_normal`` (which ``train.calibrate`` rewrites) does not apply: ``StencilNewton()``, with
        a warning. ValueError on a missing or out-of-range value."""
        stored = self.metadata.get("extraction")
        if stored is None:
            return StencilNewton()
        try:
            fitted_at = float(stored["lambda_normal"])
            solver = StencilNewton(
                max_steps=int(stored["max_steps"]),
                cg_steps=int(stored.get("cg_steps", StencilNewton.cg_steps)),
                rtol=float(stored["rtol"]),
                atol=float(stored.get("atol", StencilNewton.atol)),
                early_stop=bool(stored["early_stop"]),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"extraction: a bad stopping rule in the metadata ({e!r})") from None
        if not np.isclose(fitted_at, self.lambda_normal, rtol=1e-6, atol=0.0):
            warnings.warn(
                f"the checkpoint's extraction rule was fitted at lambda_normal = {fitted_at:g}, not at its "
                f"lambda_normal = {self.lambda_normal:g}: extracting to convergence instead (rerun "
                "python -m train.calibrate_extraction)",
                RuntimeWarning,
                stacklevel=2,
            )
            return StencilNewton()
        return solver

    @property
    def canonical_focal(self) -> float | None:
        """The focal length (pixels, at the network's width) its depth is predicted for; None for a network
        trained on metric depth as it is (train/_data.py explains the convention)."""
        f = self.metadata.get("canonical_focal")
        return None if f is None else float(f)

    def predict(self, image: Float[ArrayLike, "H W 3"], intrinsics: Intrinsics | None = None) -> Prior:
        """Prior for one RGB image in [0, 1]: softmax probabilities, unit normals, sigmoid boundaries.

        ``intrinsics`` are the image's (at its size). A network with a canonical focal length f_c needs
        them: its distribution is over d_c = d f_c / f_x, mapped back to metres by
        ``scale_depth_distribution(p, f_x / f_c)``. The image is assumed to be at the network's resolution
        (or of its aspect ratio, with intrinsics at that size).
        """
        image = jnp.asarray(image, jnp.float32)
        if image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"image must be (H, W, 3) RGB, got shape {image.shape}")
        f_c = self.canonical_focal
        if f_c is not None and intrinsics is None:
            raise ValueError(
                f"intrinsics: this network predicts depth for a focal length of {f_c:g} px at width "
                f"{self.metadata['width']}; pass the image's intrinsics"
            )
        out = self.outputs(image[None])
        offset = float(self.metadata.get("boundary_logit_offset", 0.0))
        probabilities = jax.nn.softmax(out["logits"][0], axis=-1)
        if f_c is not None:
            # fx at the network's width: the focal length in the units f_c is given in.
            fx = intrinsics.fx * (float(self.metadata["width"]) / image.shape[1])
            probabilities = scale_depth_distribution(probabilities, fx / f_c, self.config)
        return Prior(
            probabilities,
            out["normals"][0],
            # The calibration offset of `python -m train.calibrate` (0 for an uncalibrated checkpoint).
            jax.nn.sigmoid(out["boundary_logits"][0] + offset),
        )
