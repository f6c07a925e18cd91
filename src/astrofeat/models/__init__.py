"""The networks: HAFE (R2D2-U, DISK), R2D2-VGG / R2D2-Orig and LAFE, their blocks, registry and checkpoints.

Every network is a :class:`~astrofeat.models.base.DenseFeatureNet`:
``forward(image (B, 1, H, W)) -> {"des": (B, D, H/s, W/s), "det": (B, 1, H, W), "qlt": (B, 1, H, W)}``.
"""
from astrofeat.models.base import DenseFeatureNet
from astrofeat.models.r2d2 import load_r2d2_original
from astrofeat.models.registry import ARCHITECTURES, build, load, load_checkpoint, make_config, save_checkpoint

__all__ = ["ARCHITECTURES", "DenseFeatureNet", "build", "load", "load_checkpoint", "load_r2d2_original",
           "make_config", "save_checkpoint"]
