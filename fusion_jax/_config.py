"""The one frozen configuration every function of the core takes explicitly."""

from __future__ import annotations

import dataclasses

import numpy as np

from ._checks import check_weight


@dataclasses.dataclass(frozen=True)
class FusionConfig:
    """Hyper-parameters of the probability-volume pipeline.

    Frozen and hashable, so it can be a static argument of ``jax.jit``.
    Defaults follow Laidlow et al. (ICRA 2020) where the paper gives a value.
    """

    # Depth discretisation: K bins, uniform in log-depth between min and max (metres).
    num_bins: int = 64
    min_depth: float = 0.1
    max_depth: float = 12.0
    # Keyframe resolution (width x height) of every volume.
    width: int = 256
    height: int = 192
    # Photometric likelihood: p_RF = softmax_k(-SSD_k / T) per ray; T in normalised-intensity^2 units
    # summed over the 3x3 patch (9 pixels). See _photometric.py for why a softmax.
    photometric_temperature: float = 2.0
    # Fusion floor: p is clipped below by this before the log so no ray is ever all zero.
    probability_floor: float = 1e-12
    # KDE bandwidth (metres).
    kde_sigma: float = 0.1
    # Regularisers: the paper's normal term and its total-variation ablation.
    lambda_normal: float = 1e7
    lambda_tv: float = 1e2
    boundary_threshold: float = 0.4
    # The paper's reference solver: 100 steps of gradient descent, step 0.2 (TV: 0.05).
    gd_steps: int = 100
    gd_step_size: float = 0.2
    gd_step_size_tv: float = 0.05
    # optimistix solver tolerances and step budget; conjugate-gradient steps per Newton step.
    solver_rtol: float = 1e-4
    solver_atol: float = 1e-4
    solver_max_steps: int = 100
    solver_cg_steps: int = 10
    # L-BFGS only: steps of its final solve in depth itself (well posed for implicit gradients).
    solver_polish_steps: int = 10
    # Keyframe warping: occupancy of space no old voxel covers.
    unknown_occupancy: float = 0.01
    # Keyframe policy: a pixel is an inlier when its current depth projects inside the frame with
    # 3x3 SSD (normalised intensities) below inlier_ssd; a new keyframe when the inlier fraction of
    # the valid keyframe pixels drops below keyframe_inlier_fraction.
    inlier_ssd: float = 4.0
    keyframe_inlier_fraction: float = 0.6

    def __post_init__(self):
        for name in ("num_bins", "width", "height", "gd_steps", "solver_max_steps", "solver_cg_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise ValueError(f"{name} must be an int, got {v!r}")
        if self.num_bins < 2:
            raise ValueError(f"num_bins must be >= 2, got {self.num_bins}")
        check_weight(self.min_depth, "min_depth", positive=True)
        check_weight(self.max_depth, "max_depth", positive=True)
        if not (0.0 < self.min_depth < self.max_depth):
            raise ValueError(
                f"need 0 < min_depth < max_depth, got min_depth={self.min_depth}, max_depth={self.max_depth}"
            )
        if self.width < 2 or self.height < 2:
            raise ValueError(f"resolution must be at least 2x2, got {self.width}x{self.height}")
        for name in (
            "photometric_temperature",
            "probability_floor",
            "kde_sigma",
            "gd_step_size",
            "gd_step_size_tv",
            "solver_rtol",
            "solver_atol",
        ):
            check_weight(getattr(self, name), name, positive=True)
        for name in ("lambda_normal", "lambda_tv", "inlier_ssd"):
            check_weight(getattr(self, name), name)
        for name in ("gd_steps", "solver_max_steps", "solver_cg_steps", "solver_polish_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("boundary_threshold", "keyframe_inlier_fraction"):
            check_weight(getattr(self, name), name)
            if getattr(self, name) > 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        check_weight(self.unknown_occupancy, "unknown_occupancy", positive=True)
        if not self.unknown_occupancy < 1.0:
            raise ValueError(f"unknown_occupancy must be in (0, 1), got {self.unknown_occupancy}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of every image and volume."""
        return (self.height, self.width)
