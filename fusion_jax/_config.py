"""The one frozen configuration every function of the core takes explicitly."""

from __future__ import annotations

import dataclasses

import numpy as np

from ._checks import check_weight


@dataclasses.dataclass(frozen=True)
class FusionConfig:
    """Hyper-parameters of the probability-volume pipeline.

    Frozen and hashable, so it can be a static argument of ``jax.jit``: it holds what fixes the shapes
    and the discretisation (bins, resolution, KDE bandwidth) and the photometric and fusion constants.
    The extraction's regulariser weights and solver tolerances are fields of the regulariser and solver
    objects (``NormalRegulariser``, ``StencilNewton``, ...), so a sweep over them does not change the
    config. Defaults follow Laidlow et al. (ICRA 2020) where the paper gives a value.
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
    # Keyframe warping: occupancy of space no old voxel covers.
    unknown_occupancy: float = 0.01
    # Keyframe policy: a pixel is an inlier when its current depth projects inside the frame with
    # 3x3 SSD (normalised intensities) below inlier_ssd; a new keyframe when the inlier fraction of
    # the valid keyframe pixels drops below keyframe_inlier_fraction.
    inlier_ssd: float = 4.0
    keyframe_inlier_fraction: float = 0.6

    def __post_init__(self):
        for name in ("num_bins", "width", "height"):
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
        ):
            check_weight(getattr(self, name), name, positive=True)
        check_weight(self.inlier_ssd, "inlier_ssd")
        check_weight(self.keyframe_inlier_fraction, "keyframe_inlier_fraction")
        if self.keyframe_inlier_fraction > 1:
            raise ValueError(
                f"keyframe_inlier_fraction must be in [0, 1], got {self.keyframe_inlier_fraction}"
            )
        check_weight(self.unknown_occupancy, "unknown_occupancy", positive=True)
        if not self.unknown_occupancy < 1.0:
            raise ValueError(f"unknown_occupancy must be in (0, 1), got {self.unknown_occupancy}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of every image and volume."""
        return (self.height, self.width)
