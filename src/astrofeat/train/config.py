"""Typed, strict training configuration (``astrofeat train CONFIG [overrides]``, docs/training.md).

A YAML file fills :class:`TrainConfig`; an unknown key anywhere is an error. The ``model.config`` and
``loss.config`` mappings are checked against the model's and the loss's own typed configs when the
run is built, so they are strict too. Paper values (sec. V-A, Tables 4-6) are in ``configs/*.yaml``.
"""
from __future__ import annotations

import inspect
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, List, Optional, Sequence

from astrofeat.config import load_config
from astrofeat.data.augment import AugmentConfig
from astrofeat.world.config import RenderConfig

LOSSES = ("r2d2", "disk", "distill")


def loss_schema(name: str) -> tuple[type, type]:
    """(loss class, its typed config) of loss ``name``."""
    if name == "r2d2":
        from astrofeat.losses.r2d2 import R2D2Loss, R2D2LossConfig

        return R2D2Loss, R2D2LossConfig
    if name == "disk":
        from astrofeat.losses.disk import DISKLoss, DISKLossConfig

        return DISKLoss, DISKLossConfig
    if name == "distill":
        from astrofeat.losses.distill import DistillLoss, DistillLossConfig

        return DistillLoss, DistillLossConfig
    raise ValueError(f"loss.name: {name!r} is not one of {LOSSES}")


def build_loss(cfg: "TrainConfig"):
    """The loss named by ``cfg.loss`` with its strict typed config."""
    cls, schema = loss_schema(cfg.loss.name)
    loss_cfg = load_config(schema, base=dict(cfg.loss.config or {}))
    return cls(loss_cfg) if inspect.signature(cls).parameters else cls()


def call_loss(loss, *outputs, step: int, generator=None, **extra):
    """``loss(*outputs[, step][, generator=][, **extra])`` with the arguments its ``forward`` takes: the
    HAFE losses take ``(out1, out2, aflow, step, generator)``, eq. 13 ``(student, teacher, step, view)``."""
    params = inspect.signature(loss.forward).parameters
    args = list(outputs) + ([step] if "step" in params else [])
    kw = {"generator": generator} if "generator" in params and generator is not None else {}
    kw.update({k: v for k, v in extra.items() if k in params and v is not None})
    return loss(*args, **kw)


@dataclass
class ModelSection:
    """name: registry name (hafe-r2d2, hafe-disk, r2d2-vgg, lafe, lafe-sm). config: that
    architecture's typed config (e.g. ``{descriptor_dim: 128}``), filled with its defaults."""

    name: str = "hafe-r2d2"
    config: Any = None


@dataclass
class LossSection:
    """name: r2d2 (eq. 2-6), disk (eq. 7-12) or distill (eq. 13). config: that loss's typed
    hyperparameters (Tables 4-5), filled with its defaults."""

    name: str = "r2d2"
    config: Any = None


@dataclass
class DataSection:
    """Where the pairs come from and how they are augmented (sec. III-C).

    datasets: roots of pair datasets (format v1) to train on (their ``train`` split; LAFE uses every
        image not held out by a val/test pair). Never Eros or 67P (DESIGN.md).
    val_datasets: roots to validate on (their ``val`` split); empty = the ``val`` split of ``datasets``.
    render: a synthetic world instead of files (:class:`astrofeat.world.config.RenderConfig`, the
        settings of ``astrofeat render``): used when ``datasets`` is empty, rendered once into
        ``<out>/data`` (the render job resumes if killed) with its ``val`` split for validation.
    crop: training crop size c (paper: 224 HAFE, 448 LAFE). val_crop: 0 = ``crop``.
    val_max: validation pairs (HAFE) / images (LAFE) used, a fixed subset; 0 = all.
    homography_pairs: train also on H_rnd pairs (eq. 14) made from images that belong to no pair.
    hard_light_repeat: HAFE: each pair with a hard light change (sec. V-B: |alpha| >= 20 or |beta| >= 30
        deg) appears this many times per epoch; 1 = the pairs as they are.
    workers: DataLoader worker processes (0 = load in the training process).
    """

    datasets: List[str] = field(default_factory=list)
    val_datasets: List[str] = field(default_factory=list)
    render: Optional[RenderConfig] = None
    crop: int = 224
    val_crop: int = 0
    val_max: int = 64
    homography_pairs: bool = True
    hard_light_repeat: int = 1
    workers: int = 2
    augment: AugmentConfig = field(default_factory=AugmentConfig)


LR_SCHEDULES = ("constant", "cosine")


@dataclass
class TrainSection:
    """Optimiser and step budget (sec. V-A: Adam, lr 1e-3; batch 8 x 224^2 HAFE, 32 x 448^2 LAFE).

    steps: training steps (batches), not epochs. val_every: validation interval in steps (the paper
    validates every 1500). checkpoint_every: interval of the resumable checkpoint. keep_every: every
    that many steps the weights alone are also kept as ``steps/step_N`` (0 = off), so that a later
    choice among checkpoints (on a selection set) has them. log_every: CSV /
    TensorBoard interval. max_nonfinite: consecutive skipped (non-finite) steps before the run stops.
    grad_clip: clip the global gradient norm to this (0 = off). One finite spike (HAFE-R2D2 on the
    synthetic world: norm 8e4 where 0.2-1.5 is usual) fills Adam's second moment for hundreds of
    steps and destroyed the run, which the non-finite guard cannot see. init: a checkpoint whose
    weights start the network (a fresh optimiser; empty = the architecture's initialisation).
    lr_schedule: 'constant' (lr every step) or 'cosine' (lr decays to lr_final along half a cosine
    over the run's steps); warmup: steps of linear rise from 0 first. The rate is a function of the
    step alone (``learning_rate``), so a resumed run continues the same curve exactly.
    """

    steps: int = 24000
    batch: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-8
    seed: int = 0
    val_every: int = 1500
    checkpoint_every: int = 250
    keep_every: int = 0
    log_every: int = 10
    max_nonfinite: int = 50
    grad_clip: float = 0.0
    init: str = ""
    lr_schedule: str = "constant"
    lr_final: float = 0.0
    warmup: int = 0


def learning_rate(t: TrainSection, step: int) -> float:
    """Learning rate of the update that follows ``step`` completed steps (0-based): a linear warm-up
    over ``t.warmup`` steps, then ``t.lr`` (constant) or lr_final + (lr - lr_final) (1 + cos(pi u)) / 2
    with u the share of the post-warm-up steps done (cosine)."""
    if step < t.warmup:
        return t.lr * (step + 1) / (t.warmup + 1)
    if t.lr_schedule == "constant":
        return t.lr
    u = min(1.0, (step - t.warmup) / max(1, t.steps - t.warmup))
    return t.lr_final + (t.lr - t.lr_final) * 0.5 * (1.0 + math.cos(math.pi * u))


@dataclass
class RuntimeSection:
    """device: cpu or cuda. bf16: 'auto' (on when the CPU has bf16 matrix units, AMX or AVX512-BF16,
    and on CUDA devices that support it), 'on' or 'off'; the losses compute in float32 regardless.
    channels_last: NHWC memory format for the network. threads: torch intra-op threads (0 = torch's
    default). progress: show a tqdm bar."""

    device: str = "cpu"
    bf16: str = "auto"
    channels_last: bool = False
    threads: int = 0
    progress: bool = True


@dataclass
class DistillSection:
    """LAFE distillation (sec. III-B-2): the teacher (a shipped name or a checkpoint path) runs frozen
    in eval mode on the teacher image; the student learns from it with the eq. 13 loss. ``bank``: a
    teacher bank folder (``astrofeat distill-bank``, train/teacher_bank.py) to read the teacher's cell
    targets from instead of running it every step (validation still runs it)."""

    teacher: str = ""
    bank: str = ""


@dataclass
class TrainConfig:
    """One training run (``astrofeat train``). ``name`` labels logs and checkpoints."""

    name: str = "run"
    model: ModelSection = field(default_factory=ModelSection)
    loss: LossSection = field(default_factory=LossSection)
    data: DataSection = field(default_factory=DataSection)
    train: TrainSection = field(default_factory=TrainSection)
    runtime: RuntimeSection = field(default_factory=RuntimeSection)
    distill: DistillSection = field(default_factory=DistillSection)

    def check(self) -> "TrainConfig":
        if self.loss.name not in LOSSES:
            raise ValueError(f"loss.name: {self.loss.name!r} is not one of {LOSSES}")
        if (self.loss.name == "distill") != bool(self.distill.teacher):
            raise ValueError("distill.teacher: set it exactly when loss.name is 'distill' "
                             f"(loss.name={self.loss.name!r}, teacher={self.distill.teacher!r})")
        o = self.train
        for k in ("steps", "batch", "val_every", "checkpoint_every", "log_every"):
            if getattr(o, k) < 1:
                raise ValueError(f"train.{k}: must be >= 1, got {getattr(o, k)}")
        if o.lr <= 0 or o.weight_decay < 0:
            raise ValueError(f"train: lr must be > 0 and weight_decay >= 0, got {o.lr}, {o.weight_decay}")
        if o.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"train.lr_schedule: {o.lr_schedule!r} is not one of {LR_SCHEDULES}")
        if not 0 <= o.lr_final <= o.lr or o.warmup < 0 or o.warmup >= o.steps:
            raise ValueError(f"train: need 0 <= lr_final <= lr and 0 <= warmup < steps, got lr_final "
                             f"{o.lr_final}, lr {o.lr}, warmup {o.warmup}, steps {o.steps}")
        if o.keep_every < 0:
            raise ValueError(f"train.keep_every: must be >= 0 (0 = off), got {o.keep_every}")
        if o.grad_clip < 0:
            raise ValueError(f"train.grad_clip: must be >= 0 (0 = off), got {o.grad_clip}")
        # YAML 1.1 reads a bare on/off as a boolean, which reaches this str field as "True"/"False"
        self.runtime.bf16 = {"true": "on", "false": "off"}.get(str(self.runtime.bf16).lower(), self.runtime.bf16)
        if self.runtime.bf16 not in ("auto", "on", "off"):
            raise ValueError(f"runtime.bf16: {self.runtime.bf16!r} is not one of auto, on, off")
        if self.runtime.device.split(":")[0] not in ("cpu", "cuda"):
            raise ValueError(f"runtime.device: {self.runtime.device!r} is not cpu or cuda[:N]")
        if not self.data.datasets and not self.data.render:
            raise ValueError("data.datasets: name at least one pair dataset root (or data.render, a render spec)")
        if self.data.crop < 8 or self.data.crop % 8:
            raise ValueError(f"data.crop: must be a multiple of 8 (the networks' size multiple), got {self.data.crop}")
        if self.data.hard_light_repeat < 1:
            raise ValueError(f"data.hard_light_repeat: must be >= 1, got {self.data.hard_light_repeat}")
        if self.data.val_crop % 8:
            raise ValueError(f"data.val_crop: must be a multiple of 8, got {self.data.val_crop}")
        self.data.augment.check()
        return self


def load_train_config(path: str | Path | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """:class:`TrainConfig` from YAML ``path`` and dot-list ``overrides``, strict everywhere.

    Two passes: the first finds ``model.name`` and ``loss.name``; the second starts ``model.config``
    and ``loss.config`` from that network's and that loss's full default configs, so their keys can
    be overridden (``loss.config.alpha=0.2``) and an unknown key is an error like anywhere else.
    """
    from astrofeat.models.registry import make_config

    names = [o for o in overrides if o.split("=", 1)[0].strip() in ("model.name", "loss.name")]
    first = load_config(TrainConfig, path, names)
    _, schema = loss_schema(first.loss.name)
    base = {"model": {"name": first.model.name, "config": asdict(make_config(first.model.name))},
            "loss": {"name": first.loss.name, "config": asdict(schema())}}
    cfg = load_config(TrainConfig, path, overrides, base=base)
    make_config(cfg.model.name, cfg.model.config)  # value checks of the network's own config
    load_config(schema, base=cfg.loss.config)
    return cfg
