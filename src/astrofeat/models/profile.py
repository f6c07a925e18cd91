"""Parameter and multiply-accumulate (MAC) counts of a network."""
from __future__ import annotations

import copy

import torch
from torch import nn


def count_parameters(model: nn.Module) -> int:
    """Number of trainable and frozen parameters (buffers such as BatchNorm statistics excluded)."""
    return sum(p.numel() for p in model.parameters())


def count_macs(model: nn.Module, height: int = 512, width: int = 512, in_channels: int = 1) -> int:
    """MACs of one forward pass on a (1, in_channels, height, width) image, counted with forward hooks
    on every Conv2d (output elements x C_in / groups x kernel area) and Linear (output elements x
    in_features). Element-wise operations (norms, activations, pooling, interpolation) are not counted.

    Runs on the ``meta`` device (shapes only, no arithmetic), on a copy of the model.
    """
    probe = copy.deepcopy(model).to("meta").eval()
    total = [0]

    def conv_hook(m: nn.Conv2d, inputs, output) -> None:
        kh, kw = m.kernel_size
        total[0] += output.numel() * (m.in_channels // m.groups) * kh * kw

    def linear_hook(m: nn.Linear, inputs, output) -> None:
        total[0] += output.numel() * m.in_features

    for m in probe.modules():
        if isinstance(m, nn.Conv2d):
            m.register_forward_hook(conv_hook)
        elif isinstance(m, nn.Linear):
            m.register_forward_hook(linear_hook)
    with torch.no_grad():
        probe(torch.zeros(1, in_channels, height, width, device="meta"))
    return int(total[0])
