"""Training losses: differentiable AP (``ap``), R2D2 (eq. 2-6), DISK (eq. 7-12), LAFE distillation (eq. 13).

See docs/losses.md for the equations, the sampling and the choices made.
"""
from __future__ import annotations

from astrofeat.losses.ap import APLoss
from astrofeat.losses.disk import DISKLoss, DISKLossConfig
from astrofeat.losses.distill import DistillLoss, DistillLossConfig
from astrofeat.losses.r2d2 import R2D2Loss, R2D2LossConfig

__all__ = ["APLoss", "DISKLoss", "DISKLossConfig", "DistillLoss", "DistillLossConfig", "R2D2Loss", "R2D2LossConfig"]
