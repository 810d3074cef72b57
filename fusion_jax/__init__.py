"""fusion_jax: probabilistic fusion of learned depth priors with photometric cost volumes, in JAX.

The numerical core is pure JAX (arrays in, arrays out); I/O lives in ``fusion_jax.data``, the network
in ``fusion_jax.network``, the evaluation and training CLIs in ``eval`` and ``train``.
"""

from ._bins import bin_depths, bin_edges, depth_to_bin, scale_depth_distribution
from ._calibration import (
    FusionCalibration,
    calibrated_photometric_log_likelihood,
    calibrated_prior,
    calibrated_prior_log,
    frame_weight,
    fuse_warped,
)
from ._camera import Intrinsics, as_pose, backproject, relative_pose
from ._config import FusionConfig
from ._extraction import (
    Extraction,
    argmax_depth,
    expected_depth,
    extract_depth,
    extraction_cost,
    initial_depth,
)
from ._fusion import fuse, fuse_log_likelihood
from ._image import bilinear_sample, box_sum_3x3, normalise_image
from ._kde import kde_log_pdf, kde_neg_log_pdf_curvature, kde_pdf
from ._mapper import (
    KeyframeState,
    add_frame,
    extract,
    init_keyframe,
    inlier_fraction,
    needs_new_keyframe,
)
from ._newton import AbstractCoupling, StencilNewton
from ._occupancy import (
    distribution_to_occupancy,
    occupancy_to_distribution,
    warp_distribution,
    warp_occupancy,
)
from ._photometric import (
    normalised_cost_volume,
    patch_ssd,
    photometric_cost_volume,
    photometric_log_likelihood,
    photometric_logits,
    warp_coordinates,
)
from ._prior import Prior, constant_prior, uniform_prior
from ._reconstruct import KeyframeDepth, Reconstruction, point_cloud, reconstruct
from ._regularisers import normal_cost, normal_cost_hessian, normal_residuals, tv_cost, tv_cost_majoriser
from ._stencil import Multigrid, Stencil, solve_stencil
from ._uncertainty import depth_std, entropy

__all__ = [
    "AbstractCoupling",
    "Extraction",
    "FusionCalibration",
    "FusionConfig",
    "Intrinsics",
    "KeyframeDepth",
    "KeyframeState",
    "Multigrid",
    "Prior",
    "Reconstruction",
    "Stencil",
    "StencilNewton",
    "add_frame",
    "argmax_depth",
    "as_pose",
    "backproject",
    "bilinear_sample",
    "bin_depths",
    "bin_edges",
    "scale_depth_distribution",
    "box_sum_3x3",
    "calibrated_photometric_log_likelihood",
    "calibrated_prior",
    "calibrated_prior_log",
    "constant_prior",
    "depth_std",
    "depth_to_bin",
    "distribution_to_occupancy",
    "entropy",
    "expected_depth",
    "extract",
    "extract_depth",
    "extraction_cost",
    "fuse",
    "fuse_log_likelihood",
    "fuse_warped",
    "frame_weight",
    "init_keyframe",
    "initial_depth",
    "inlier_fraction",
    "kde_log_pdf",
    "kde_neg_log_pdf_curvature",
    "kde_pdf",
    "needs_new_keyframe",
    "normal_cost",
    "normal_cost_hessian",
    "normal_residuals",
    "normalise_image",
    "normalised_cost_volume",
    "occupancy_to_distribution",
    "patch_ssd",
    "photometric_cost_volume",
    "photometric_log_likelihood",
    "photometric_logits",
    "point_cloud",
    "reconstruct",
    "relative_pose",
    "solve_stencil",
    "tv_cost",
    "tv_cost_majoriser",
    "uniform_prior",
    "warp_coordinates",
    "warp_distribution",
    "warp_occupancy",
]
