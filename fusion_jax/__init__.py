"""fusion_jax: probabilistic fusion of learned depth priors with photometric cost volumes, in JAX.

The numerical core is pure JAX (arrays in, arrays out); I/O lives in ``fusion_jax.data``, the network
in ``fusion_jax.network``, the evaluation and training CLIs in ``eval`` and ``train``.

    state = init_keyframe(image, pose, prior, config)          # the volume starts as the prior
    state = add_frame(state, image, pose, intrinsics, config)  # fuse a reference frame
    extract_depth(state.probabilities, intrinsics, config,     # the depth map
                  regulariser=NormalRegulariser.from_prior(state.prior), solver=StencilNewton())
"""

from ._bins import bin_depths as bin_depths
from ._bins import bin_edges as bin_edges
from ._bins import depth_to_bin as depth_to_bin
from ._bins import scale_depth_distribution as scale_depth_distribution
from ._calibration import FusionCalibration as FusionCalibration
from ._calibration import calibrated_photometric_log_likelihood as calibrated_photometric_log_likelihood
from ._calibration import calibrated_prior as calibrated_prior
from ._calibration import calibrated_prior_log as calibrated_prior_log
from ._calibration import frame_weight as frame_weight
from ._calibration import fuse_warped as fuse_warped
from ._camera import Intrinsics as Intrinsics
from ._camera import as_pose as as_pose
from ._camera import backproject as backproject
from ._camera import relative_pose as relative_pose
from ._config import FusionConfig as FusionConfig
from ._extraction import argmax_depth as argmax_depth
from ._extraction import expected_depth as expected_depth
from ._extraction import extract_depth as extract_depth
from ._extraction import extraction_cost as extraction_cost
from ._fusion import fuse as fuse
from ._fusion import fuse_log_likelihood as fuse_log_likelihood
from ._image import box_sum_3x3 as box_sum_3x3
from ._image import normalise_image as normalise_image
from ._kde import kde_log_pdf as kde_log_pdf
from ._kde import kde_neg_log_pdf_curvature as kde_neg_log_pdf_curvature
from ._kde import kde_pdf as kde_pdf
from ._likelihood import AbstractLikelihood as AbstractLikelihood
from ._likelihood import FrameLikelihood as FrameLikelihood
from ._likelihood import PaperLikelihood as PaperLikelihood
from ._likelihood import parallax_weight as parallax_weight
from ._mapper import KeyframeState as KeyframeState
from ._mapper import add_frame as add_frame
from ._mapper import frame_log_likelihood as frame_log_likelihood
from ._mapper import fuse_frame as fuse_frame
from ._mapper import init_keyframe as init_keyframe
from ._mapper import inlier_fraction as inlier_fraction
from ._mapper import needs_new_keyframe as needs_new_keyframe
from ._mapper import prior_volume as prior_volume
from ._mapper import refine_pose as refine_pose
from ._mapper import sequence_scale as sequence_scale
from ._newton import AbstractCoupling as AbstractCoupling
from ._newton import StencilQuasiNewton as StencilQuasiNewton
from ._occupancy import distribution_to_occupancy as distribution_to_occupancy
from ._occupancy import occupancy_to_distribution as occupancy_to_distribution
from ._occupancy import warp_distribution as warp_distribution
from ._occupancy import warp_occupancy as warp_occupancy
from ._photometric import epipolar_steps as epipolar_steps
from ._photometric import fuse_photometric as fuse_photometric
from ._photometric import normalised_cost_volume as normalised_cost_volume
from ._photometric import patch_ssd as patch_ssd
from ._photometric import photometric_cost_volume as photometric_cost_volume
from ._photometric import photometric_log_likelihood as photometric_log_likelihood
from ._photometric import photometric_logits as photometric_logits
from ._photometric import warp_coordinates as warp_coordinates
from ._pose import AbstractPoseRefinement as AbstractPoseRefinement
from ._pose import NoPoseRefinement as NoPoseRefinement
from ._pose import RotationRefinement as RotationRefinement
from ._pose import quadratic_search as quadratic_search
from ._prior import Prior as Prior
from ._prior import constant_prior as constant_prior
from ._prior import uniform_prior as uniform_prior
from ._reconstruct import KeyframeDepth as KeyframeDepth
from ._reconstruct import PriorModel as PriorModel
from ._reconstruct import Reconstruction as Reconstruction
from ._reconstruct import point_cloud as point_cloud
from ._reconstruct import reconstruct as reconstruct
from ._reconstruct import shipped_network_prior as shipped_network_prior
from ._regularisers import REGULARISERS as REGULARISERS
from ._regularisers import AbstractRegulariser as AbstractRegulariser
from ._regularisers import NoRegulariser as NoRegulariser
from ._regularisers import NormalRegulariser as NormalRegulariser
from ._regularisers import TVRegulariser as TVRegulariser
from ._scale import AbstractScaleModel as AbstractScaleModel
from ._scale import FixedScale as FixedScale
from ._scale import ScaleAdaptation as ScaleAdaptation
from ._scale import ScaleEstimate as ScaleEstimate
from ._scale import estimate_prior_scale as estimate_prior_scale
from ._scale import scale_log_posterior as scale_log_posterior
from ._solvers import SOLVERS as SOLVERS
from ._solvers import AbstractExtractionSolver as AbstractExtractionSolver
from ._solvers import Extraction as Extraction
from ._solvers import ExtractionCost as ExtractionCost
from ._solvers import ExtractionResult as ExtractionResult
from ._solvers import HierarchicalLBFGS as HierarchicalLBFGS
from ._solvers import NoSolver as NoSolver
from ._solvers import PaperGD as PaperGD
from ._solvers import StencilNewton as StencilNewton
from ._solvers import stop_reason as stop_reason
from ._stencil import Multigrid as Multigrid
from ._stencil import Stencil as Stencil
from ._stencil import solve_stencil as solve_stencil
from ._uncertainty import depth_std as depth_std
from ._uncertainty import entropy as entropy
