"""The one interface of every dense network (DESIGN.md, "Dense network output").

``forward(image (B, 1, H, W) float in [0, 1]) -> {"des": (B, D, H/s, W/s) L2-normalised over channels,
"det": (B, 1, H, W) in [0, 1], "qlt": (B, 1, H, W) in [0, 1]}``, with ``qlt`` all ones for networks
that have no reliability head. ``s`` = :attr:`DenseFeatureNet.stride`. H and W must be multiples of
:attr:`DenseFeatureNet.size_multiple` (8 for every network).

``forward(image, raw=True)`` is for losses: it returns ``des_raw`` (the descriptor map *before*
L2 normalisation, so a loss can normalise only the sampled descriptors), ``det``, ``qlt`` and the
pre-activation maps ``det_logits`` (and ``qlt_logits`` where a reliability head exists).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class DenseFeatureNet(nn.Module):
    """Base of R2D2-U, DISK, R2D2-VGG and LAFE: declared strides, sizes and the input check.

    Attributes: ``stride`` (descriptor-map stride s), ``descriptor_dim`` (D), ``size_multiple`` (H and
    W must be multiples of it), ``native_multiple`` (sizes that need no internal padding),
    ``min_size`` (smallest H and W), ``arch_name`` (registry name, set by
    :func:`astrofeat.models.registry.build`), ``config``.
    """

    stride: int = 1
    descriptor_dim: int = 128
    size_multiple: int = 8
    native_multiple: int = 8
    min_size: int = 8
    arch_name: str = ""

    def check_input(self, x: torch.Tensor) -> None:
        """Raise ``ValueError`` unless ``x`` is (B, 1, H, W) with H, W multiples of ``size_multiple``."""
        name = self.arch_name or type(self).__name__
        if x.dim() != 4 or x.shape[1] != 1:
            raise ValueError(f"{name}: expected a grayscale batch (B, 1, H, W), got shape {tuple(x.shape)}")
        h, w = x.shape[-2], x.shape[-1]
        m = self.size_multiple
        if h % m != 0 or w % m != 0:
            raise ValueError(f"{name}: image height and width must be multiples of {m}, got {h}x{w} "
                             f"(pad or crop the image first)")
        if h < self.min_size or w < self.min_size:
            raise ValueError(f"{name}: image must be at least {self.min_size}x{self.min_size}, got {h}x{w}")

    @staticmethod
    def output(des_raw: torch.Tensor, det_logits: torch.Tensor, det: torch.Tensor,
               qlt_logits: torch.Tensor | None, qlt: torch.Tensor | None, raw: bool) -> dict[str, torch.Tensor]:
        """Assemble the output dict of the contract (or the raw dict for losses)."""
        if qlt is None:
            qlt = torch.ones_like(det)
        if raw:
            out = {"des_raw": des_raw, "det": det, "qlt": qlt, "det_logits": det_logits}
            if qlt_logits is not None:
                out["qlt_logits"] = qlt_logits
            return out
        return {"des": F.normalize(des_raw, p=2.0, dim=1), "det": det, "qlt": qlt}
