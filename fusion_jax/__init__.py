"""fusion_jax: probabilistic fusion of learned depth priors with photometric cost volumes, in JAX."""

from ._bins import bin_depths, bin_edges, depth_to_bin
from ._camera import Intrinsics, backproject, pose_from_matrix, relative_pose
from ._config import FusionConfig

__all__ = [
    "FusionConfig",
    "Intrinsics",
    "backproject",
    "bin_depths",
    "bin_edges",
    "depth_to_bin",
    "pose_from_matrix",
    "relative_pose",
]
from ._prior import Prior, constant_prior, uniform_prior  # noqa: E402

__all__ += ["Prior", "constant_prior", "uniform_prior"]
