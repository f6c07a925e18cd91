"""A faster LAFE from a trained one: a new stem regressed onto the old network's stride-4 features.

``astrofeat stem-transfer SOURCE --bank BANK --out CKPT`` builds the LAFE of ``SOURCE``'s
configuration with ``stem="s4"`` (:class:`~astrofeat.models.backbones.Stride4Stem` in place of the
backbone's stem and its blocks up to stride 4; ``--stem s4dw`` for its factored form, also from an ``s4``
LAFE, whose stem is then the one replaced), copies every other weight (the stride-8 blocks, the
detection and descriptor heads) and trains only the new stem, the rest frozen, to reproduce the old
layers' output on the teacher bank's crops:

    L = mean ||stem_new(x) - layers_old(x)||²      over (B, C, H/4, W/4)

so the network starts its distillation close to the one it replaces (block-wise replacement, as in
network compression by layer substitution) instead of from random features feeding trained blocks.
The result is a checkpoint for ``train.init``; the distillation from the bank then trains all of it.
The crops are the bank's ``image`` array (``(N, 1, c, c)`` float16): no teacher runs here.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn


def stem_transfer_model(source, stem_channels: int = 48, stem: str = "s4") -> tuple[nn.Module, nn.Module]:
    """``(new, old_layers)``: the ``stem`` LAFE of ``source``'s config with every weight but the stem copied
    from ``source``, and the source's layers the new stem replaces, frozen: for a source with the backbone's
    own stem, that stem and its blocks up to stride 4; for a source with a stride-4 stem of another kind
    (``s4`` -> ``s4dw``), that stem, whose first convolution and BN (the same shapes) start the new one."""
    from astrofeat.models.backbones import STEMS, STRIDE4_STEMS
    from astrofeat.models.registry import build

    if stem not in STRIDE4_STEMS:
        raise ValueError(f"stem-transfer: the new stem must be one of {STRIDE4_STEMS}, got {stem!r}")
    source_stem = getattr(getattr(source, "config", None), "stem", None)
    if type(source).__name__ != "LAFE" or source_stem not in STEMS or source_stem == stem:
        raise ValueError(f"stem-transfer needs a LAFE whose stem differs from the new {stem!r}, got "
                         f"{type(source).__name__} (stem {source_stem!r})")
    new = build(source.arch_name, replace(source.config, stem=stem, stem_channels=stem_channels))
    first = new.backbone.first_block if source_stem == "backbone" else 0  # source blocks the new stem replaces
    old_modules = list(source.backbone)
    new_state = new.state_dict()
    for k, v in source.state_dict().items():
        if k.startswith("backbone."):
            idx, rest = k.split(".", 2)[1:]
            idx = int(idx)
            if idx <= first:  # the stem (0) and blocks 1..first, replaced
                if idx == 0 and source_stem in STRIDE4_STEMS and rest.split(".")[0] in ("0", "1") \
                        and new_state[k].shape == v.shape:
                    new_state[k] = v.clone()  # the 6x6 stride-4 conv and its BN: a warm start
                continue
            k = f"backbone.{idx - first}.{rest}"
        if new_state[k].shape != v.shape:
            raise ValueError(f"stem-transfer: {k} has shape {tuple(v.shape)} in the source, "
                             f"{tuple(new_state[k].shape)} in the new network")
        new_state[k] = v.clone()
    new.load_state_dict(new_state)
    old = nn.Sequential(*old_modules[:first + 1]).eval()
    for p in old.parameters():
        p.requires_grad_(False)
    return new, old


def _errors(out: torch.Tensor, target: torch.Tensor) -> tuple[float, float]:
    """``(mean squared error, ||out - target|| / ||target||)``."""
    diff = out - target
    return float(torch.mean(diff ** 2)), float(torch.linalg.vector_norm(diff) / torch.linalg.vector_norm(target).clamp_min(1e-12))


def transfer_stem(source, bank: str | Path, steps: int = 1500, batch: int = 16, lr: float = 3e-3,
                  stem_channels: int = 48, seed: int = 0, progress: bool = True, log: list | None = None,
                  stem: str = "s4") -> nn.Module:
    """Train the new stem of :func:`stem_transfer_model` on the bank's crops (Adam, cosine decay to
    0.01 lr; the other weights frozen and left bit-identical). Returns the new network in eval mode;
    ``log`` (if given) receives ``(step, loss, relative error)`` every 50 steps, the relative error
    being ``||new - old|| / ||old||`` on that batch."""
    from astrofeat.train.teacher_bank import bank_crops, open_bank

    new, old = stem_transfer_model(source, stem_channels, stem)
    images = open_bank(bank)[1]["image"]
    trained = new.backbone[0]  # the new stem
    rng = np.random.default_rng(seed)
    trained.train()
    with torch.no_grad():  # data-dependent start: the projection's BN gives each channel the target's mean and spread
        x = bank_crops(images, 64, rng)
        target = old(x)
        norm = trained[-1]
        norm.weight.copy_(target.std(dim=(0, 2, 3)).clamp_min(1e-3))
        norm.bias.copy_(target.mean(dim=(0, 2, 3)))
        if log is not None:
            log.append((0, *_errors(trained(x), target)))

    def loss_of(x: torch.Tensor, logged: bool):
        with torch.no_grad():
            target = old(x)
        out = trained(x)
        return torch.mean((out - target) ** 2), (_errors(out.detach(), target) if logged else None)

    fit_part(new, trained, lambda: bank_crops(images, batch, rng), loss_of, rng, steps, lr, "stem transfer",
             progress, log)
    return new.eval()


def fit_part(network: nn.Module, part: nn.Module, draw, loss_of, rng: np.random.Generator, steps: int, lr: float,
             desc: str, progress: bool = True, log: list | None = None) -> None:
    """Train ``part`` (a module of ``network``) alone, the rest of ``network`` frozen and left bit-identical:
    Adam at ``lr`` with cosine decay to 0.01 lr over ``steps`` steps, each on a batch ``draw()`` flipped left to
    right with probability 1/2 (the bank's crops are the teacher's view; flips add variety for free).
    ``loss_of(x, logged)`` returns the loss and, when ``logged``, a tuple that ``log`` (if given) receives after
    the step number every 50 steps and at the last. Used by the stem and head transfers."""
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    for p in network.parameters():
        p.requires_grad_(False)
    for p in part.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(part.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * s / steps)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc=desc, unit="step")
    for step in range(1, steps + 1):
        x = draw()
        if rng.random() < 0.5:
            x = x.flip(-1)
        logged = log is not None and (step % 50 == 0 or step == steps)
        loss, record = loss_of(x, logged)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if logged:
            log.append((step, *record))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss.detach()):.4g}")
    if bar is not None:
        bar.close()
