"""A cheaper LAFE descriptor head from a trained one: prune the head's GIRB and regress it onto the old head.

``astrofeat head-transfer SOURCE --bank BANK --expansion 3 --out CKPT`` builds the LAFE of ``SOURCE``'s
configuration with ``desc_expansion`` = ``expansion`` (the descriptor GIRB's hidden width
``C_in * expansion``; session 10's LAFE had 6, the shipped one since session 12 has 3), copies every other
weight, and starts the new head from the old one's most important hidden channels (structured pruning):
channel ``j`` of the expansion keeps its 1x1 expansion row, both batch norms and its depthwise kernel, and
its column of the projection. The importance of ``j`` is its mean absolute activation after the depthwise
stage on bank crops times the norm of its column in the head's linear end (projection, its batch norm and
the final 1x1 conv folded into one ``D x C_exp`` matrix), i.e. how much it moves the raw descriptor. Then
only the head trains, the backbone frozen, to reproduce the old dense descriptors at every stride-8 cell:

    L = mean over cells (1 - <d_new, d_old>)        d = des_raw / ||des_raw||, (B, D, H/8, W/8)

which is the quantity bilinear sampling reads (sec. III-D). The cell graph's cost (Fig. 3 head on the
keypoints' cells, extract/onnx_head.py) is linear in the hidden width, so expansion 3 halves it. The
result is a checkpoint for ``train.init``; a distillation from the bank can train all of it afterwards.

``--unblur`` (session 19) folds a source's fixed descriptor filter (``desc_blur``) into the head: the new
LAFE has no filter and its head learns the source's *filtered* descriptors, so the smoother map costs no
cell-graph work at deployment (the filter needs each sampled cell's 3x3 neighbours, ~2.5x the cells). The
expansion may then equal the source's (every channel kept, nothing pruned).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


def _folded_linear_end(head: nn.Sequential) -> torch.Tensor:
    """(D, C_exp): the head's projection conv, its BN scale and the final 1x1 conv as one matrix (the
    part of the head after the depthwise stage, without its constant bias)."""
    girb, final = head[0], head[1]
    conv, bn = girb.project[0], girb.project[1]
    w = conv.weight[:, :, 0, 0] * (bn.weight / torch.sqrt(bn.running_var + bn.eps))[:, None]  # (C, C_exp)
    return final.weight[:, :, 0, 0] @ w  # (D, C_exp)


def channel_importance(source, images: torch.Tensor) -> torch.Tensor:
    """(C_exp,) importance of each hidden channel of ``source``'s descriptor GIRB on ``images`` (B, 1, H, W):
    mean |activation after the depthwise stage| x norm of the channel's column of the folded linear end."""
    girb = source.descriptor[0]
    if source.training:
        raise ValueError("channel_importance: put the source in eval mode (its batch norms would use and change "
                         "batch statistics)")
    with torch.no_grad():
        f = source.backbone(images)
        act = girb.depthwise(girb.expand(f))  # (B, C_exp, h, w)
        return act.abs().mean(dim=(0, 2, 3)) * torch.linalg.vector_norm(_folded_linear_end(source.descriptor), dim=0)


def head_transfer_model(source, expansion: int, images: torch.Tensor, unblur: bool = False
                        ) -> tuple[nn.Module, torch.Tensor]:
    """``(new, kept)``: the LAFE of ``source``'s config with ``desc_expansion=expansion`` (and, with
    ``unblur``, no ``desc_blur``), every weight outside the descriptor GIRB copied, the GIRB's hidden channels
    the ``C_in * expansion`` most important of the source's (:func:`channel_importance` on ``images``),
    ``kept`` their indices (sorted)."""
    from astrofeat.models.registry import build

    cfg = getattr(source, "config", None)
    if type(source).__name__ != "LAFE" or cfg is None:
        raise ValueError(f"head-transfer needs a LAFE, got {type(source).__name__}")
    if getattr(cfg, "desc_context", False):
        raise ValueError("head-transfer: the source has a descriptor context (desc_context); its head input is not "
                         "the backbone's map, which this transfer regresses on")
    if cfg.desc_se:
        raise ValueError("head-transfer: the source's descriptor head has squeeze-excitation; pruning it is not "
                         "supported")
    if getattr(cfg, "fine", False):
        raise ValueError("head-transfer: the source has the stride-4 decoder (model.config.fine), which adds its "
                         "residual to the head's raw map: a head fitted to the normalised stride-8 descriptors "
                         "would change that sum; transfer a stride-8 LAFE")
    if unblur and not getattr(cfg, "desc_blur", 0.0):
        raise ValueError("head-transfer --unblur: the source has no descriptor filter (model.config.desc_blur)")
    top = cfg.desc_expansion if unblur else cfg.desc_expansion - 1
    if not 2 <= expansion <= top:
        raise ValueError(f"head-transfer: expansion must be in [2, {top}] ({'at most' if unblur else 'below'} the "
                         f"source's {cfg.desc_expansion}; 1 leaves no expansion conv), got {expansion}")
    new_cfg = replace(cfg, desc_expansion=expansion)
    if unblur:
        new_cfg = replace(new_cfg, desc_blur=0.0)
    new = build(source.arch_name, new_cfg)
    c_exp = new.descriptor[0].cfg.expanded_channels
    kept = torch.sort(torch.topk(channel_importance(source, images), c_exp).indices).values
    state = new.state_dict()
    for k, v in source.state_dict().items():
        if not k.startswith("descriptor.0."):
            state[k] = v.clone()
            continue
        part = k.split(".")[2]  # expand | depthwise | project
        if v.ndim == 0:  # BN's num_batches_tracked
            state[k] = v.clone()
        elif part == "project" and v.ndim == 4:
            state[k] = v[:, kept].clone()  # the projection's input columns
        elif part in ("expand", "depthwise"):
            state[k] = v[kept].clone()  # conv rows / depthwise kernels / BN entries of the kept channels
        else:
            state[k] = v.clone()  # the projection's BN (over C_out)
        if state[k].shape != new.state_dict()[k].shape:
            raise ValueError(f"head-transfer: {k} pruned to {tuple(state[k].shape)}, the new head needs "
                             f"{tuple(new.state_dict()[k].shape)}")
    new.load_state_dict(state)
    return new.eval(), kept


def _cosine_loss(new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """mean over (B, h, w) of 1 - cos between (B, D, h, w) maps."""
    return torch.mean(1.0 - (F.normalize(new, dim=1) * F.normalize(old, dim=1)).sum(dim=1))


def transfer_head(source, bank: str | Path, expansion: int = 3, steps: int = 3000, batch: int = 16,
                  lr: float = 1e-3, seed: int = 0, progress: bool = True, log: list | None = None,
                  unblur: bool = False) -> nn.Module:
    """Prune (:func:`head_transfer_model`, importance on 64 bank crops) and train the new descriptor head on
    the bank's crops (``image``, (N, 1, c, c) float16; Adam, cosine decay to 0.01 lr, the backbone and the
    detection head frozen and left bit-identical, BN statistics of the head fixed). Returns the new network in
    eval mode; ``log`` (if given) receives ``(step, loss, mean cosine)`` every 50 steps and at step 0."""
    from astrofeat.train.stem_transfer import fit_part
    from astrofeat.train.teacher_bank import bank_crops, open_bank

    images = open_bank(bank)[1]["image"]
    rng = np.random.default_rng(seed)
    source = source.eval()
    new, _ = head_transfer_model(source, expansion, bank_crops(images, 64, rng), unblur=unblur)
    new.eval()  # the head's BN keeps the pruned channels' running statistics
    head = new.descriptor

    def loss_of(x: torch.Tensor, logged: bool):
        with torch.no_grad():
            f = source.backbone(x)
            target = source.descriptor_map(f)  # as extraction reads it: with the source's filter, if any
        loss = _cosine_loss(head(f), target)
        value = float(loss.detach()) if logged else 0.0
        return loss, ((value, 1.0 - value) if logged else None)

    if log is not None:
        with torch.no_grad():
            loss0 = float(loss_of(bank_crops(images, batch, rng), False)[0])
        log.append((0, loss0, 1.0 - loss0))
    fit_part(new, head, lambda: bank_crops(images, batch, rng), loss_of, rng, steps, lr, "head transfer",
             progress, log)
    for p in new.parameters():
        p.requires_grad_(True)
    return new.eval()
