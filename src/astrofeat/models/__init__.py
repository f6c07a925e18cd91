"""The networks: HAFE (R2D2-U, DISK), R2D2-VGG / R2D2-Orig and LAFE, their blocks, registry and checkpoints.

Every network is a :class:`~astrofeat.models.base.DenseFeatureNet`:
``forward(image (B, 1, H, W)) -> {"des": (B, D, H/s, W/s), "det": (B, 1, H, W), "qlt": (B, 1, H, W)}``.

Names are resolved lazily so that ``astrofeat --help`` (which imports ``models.commands``) does not import torch.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "DenseFeatureNet": "astrofeat.models.base",
    "load_r2d2_original": "astrofeat.models.r2d2",
    "ARCHITECTURES": "astrofeat.models.registry",
    "build": "astrofeat.models.registry",
    "load": "astrofeat.models.registry",
    "load_checkpoint": "astrofeat.models.registry",
    "make_config": "astrofeat.models.registry",
    "save_checkpoint": "astrofeat.models.registry",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'astrofeat.models' has no attribute {name!r}")
