"""The single-view prior network (Laidlow et al., ICRA 2020): architecture, losses, weights, checkpoints.

Normal convention: camera frame (x right, y down, z forward), unit length, facing the camera, so a
fronto-parallel wall has n = (0, 0, -1) -- the same as ``fusion_jax.Prior`` and
``fusion_jax.data.normals_from_depth``.
"""

from ._checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from ._losses import balanced_bce_loss, normal_loss, ordinal_loss, ordinal_loss_per_pixel
from ._model import BACKBONES, DepthPriorNet
from ._predictor import DEFAULT_CHECKPOINT, PriorNetwork
from ._pretrained import (
    PretrainedError,
    load_efficientnet_lite0,
    load_torchvision_resnet,
    load_torchvision_resnet50,
    read_state_dict,
)

__all__ = [
    "BACKBONES",
    "DEFAULT_CHECKPOINT",
    "Checkpoint",
    "CheckpointError",
    "DepthPriorNet",
    "PretrainedError",
    "PriorNetwork",
    "balanced_bce_loss",
    "load_checkpoint",
    "load_efficientnet_lite0",
    "load_torchvision_resnet",
    "load_torchvision_resnet50",
    "normal_loss",
    "ordinal_loss",
    "ordinal_loss_per_pixel",
    "read_state_dict",
    "save_checkpoint",
]
