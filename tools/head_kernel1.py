"""A LAFE whose descriptor-head GIRB has a 1x1 "depthwise" kernel, started from a trained 3x3 one.

With ``model.config.desc_kernel=1`` the head is pointwise, so ONNX Runtime's cell graph runs it on the
keypoints' bilinear corner cells only (no neighbourhood to expand, no per-tap gathers:
``extract/onnx_head.py``). Each 3x3 depthwise filter becomes the sum of its nine taps (exact where the
expanded features are constant over the 3x3 cells); every other weight is copied. The result is a
``train.init`` for a distillation run with ``model.config.desc_kernel=1``:

    python tools/head_kernel1.py runs/lafe/best_mscore runs/lafe_k1_init
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import torch

from astrofeat.models.registry import build, load, save_checkpoint


def kernel1_model(source: torch.nn.Module) -> torch.nn.Module:
    """The ``desc_kernel=1`` LAFE of ``source``'s config with its weights (depthwise taps summed)."""
    if type(source).__name__ != "LAFE" or source.config.desc_kernel == 1:
        raise ValueError(f"needs a LAFE with a k x k descriptor head (k > 1), got {type(source).__name__}")
    new = build(source.arch_name, replace(source.config, desc_kernel=1))
    state = new.state_dict()
    for k, v in source.state_dict().items():
        if k == "descriptor.0.depthwise.0.weight":
            v = v.sum(dim=(2, 3), keepdim=True)
        if state[k].shape != v.shape:
            raise ValueError(f"{k}: {tuple(v.shape)} in the source, {tuple(state[k].shape)} in the new network")
        state[k] = v.clone()
    new.load_state_dict(state)
    return new.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", help="LAFE checkpoint folder or shipped name")
    ap.add_argument("out", help="checkpoint folder to write")
    args = ap.parse_args()
    net = kernel1_model(load(args.source))
    save_checkpoint(net, args.out, {"notes": f"desc_kernel=1 from {args.source} (depthwise taps summed)"})
    print(f"{args.out}: LAFE with desc_kernel=1 ({sum(p.numel() for p in net.parameters())} parameters)")


if __name__ == "__main__":
    main()
