"""The training loop (sec. V-A): Adam, a step budget, validation, atomic resumable checkpoints.

Run directory (``--out``)::

    config.yaml                  the fully resolved config of the run
    last/ model.safetensors, model.json        latest weights (astrofeat.load(".../last"))
          trainer_state.safetensors (+ .json)  everything --resume needs, one atomic file
    best/ model.safetensors, model.json        weights with the best validation metric so far
    best_mscore/                               distillation only: the best validation M-Score so far
    steps/step_N/                              weights of step N, every train.keep_every steps (0 = none)
    train.csv, val.csv, events.csv             logs (events: skipped non-finite steps, resumes)
    tb/                                        TensorBoard scalars

Exact resume. A step's randomness is a pure function of ``(seed, rank, step)``: the batch comes from
the sample stream of :mod:`astrofeat.data.torch_datasets`, and the loss's sampling generator and
torch's global generator are reseeded from the step number before each step. The trainer state
holds the network's and loss's tensors and Adam's moments. A run stopped after step t and resumed
therefore computes the same steps t+1, t+2, ... as an uninterrupted run, bit for bit on one device.

Multi-GPU: launched under ``torchrun`` (``WORLD_SIZE > 1``) each process trains on ``cuda:LOCAL_RANK``
with DistributedDataParallel; ranks read disjoint samples (:class:`StreamSampler`); rank 0 validates,
logs and saves. On a CPU one process is used.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from astrofeat.config import save_config, to_dict
from astrofeat.data.torch_datasets import (PairTrainingSet, PairValidationSet, SingleImageSet, StreamSampler,
                                           collate, worker_init_fn)
from astrofeat.io import atomic_write_text
from astrofeat.stop import StopFlag
from astrofeat.losses.distill import CELL_TARGET_KEYS
from astrofeat.train.config import TrainConfig, build_loss, call_loss, learning_rate
from astrofeat.train.logs import CsvLog, summary_writer
from astrofeat.train.runtime import hardware_description, step_seed, use_bf16
from astrofeat.train.state import STATE_FILE, check_resumable, load_trainer_state, save_trainer_state
from astrofeat.train.validation import distill_loss, pair_m_score


class Trainer:
    """One training run of ``cfg`` writing to ``out``.

    ``resume=True`` continues from ``out/last/trainer_state.safetensors`` (the config must match the
    saved one except for :data:`~astrofeat.train.state.RESUMABLE_CHANGES`). ``on_step(step, terms)`` and
    ``on_validation(step, metrics)`` are optional callbacks (e.g. for Ray Tune reporting).
    """

    def __init__(self, cfg: TrainConfig, out: str | Path, resume: bool = False,
                 on_step: Callable[[int, dict], None] | None = None,
                 on_validation: Callable[[int, dict], None] | None = None):
        self.cfg = cfg.check()
        self.out = Path(out)
        self.on_step, self.on_validation = on_step, on_validation
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        rt = cfg.runtime
        if rt.threads > 0:
            torch.set_num_threads(rt.threads)
        if self.world_size > 1:
            self._init_distributed()
        else:
            self.device = torch.device(rt.device)
            if self.device.type == "cuda" and not torch.cuda.is_available():
                raise ValueError("runtime.device: cuda requested but torch sees no CUDA device")
        self.bf16 = use_bf16(rt.bf16, self.device)
        self.is_main = self.rank == 0
        self.step = 0
        self.skipped = 0
        self.best: dict = {}
        self.init_note = ""  # what train.init left fresh, for events.csv
        self.best_mscore: dict = {}  # distillation: best/ follows the loss (sec. V-A), best_mscore/ the M-Score
        self.wall_time = 0.0
        self.datasets_used: list[str] = []

        from astrofeat.models.registry import build, load

        torch.manual_seed(cfg.train.seed)
        self.model = build(cfg.model.name, cfg.model.config)
        if cfg.train.init and not resume:  # a resumed run reads its own weights below
            start = load(cfg.train.init)
            if start.arch_name == "hafe-disk" and self.model.arch_name == "hafe-r2d2":
                from astrofeat.models.peers import init_r2d2u_from_disk

                init_r2d2u_from_disk(self.model, start)  # U-Net + descriptor layer; R2D2 heads fresh
                start = self.model
            if start.arch_name != self.model.arch_name:
                raise ValueError(f"train.init: {cfg.train.init} holds a {start.arch_name}, not a {self.model.arch_name}")
            try:
                self._load_start(start)
            except RuntimeError as e:
                raise ValueError(f"train.init: {cfg.train.init} does not fit model.config ({str(e).splitlines()[0]}; "
                                 f"its config: {start.config})") from None
        self.model = self.model.to(self.device)
        if rt.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.loss = build_loss(cfg).to(self.device)
        self.reference, self.reference_sha256 = self._reference(cfg)
        self.teacher, self.teacher_sha256 = None, None
        if cfg.loss.name == "distill":
            # a resume must distil from the same weights, not just the same path (a run directory's
            # last/ moves on when its training continues)
            self.teacher, self.teacher_sha256 = self._frozen(cfg.distill.teacher)
        params = list(self.model.parameters()) + list(self.loss.parameters())
        self.optimizer = torch.optim.Adam(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
        self.net = self.model
        if self.world_size > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
        self.generator = torch.Generator()

        self._build_data()
        self._resumed, self._logs_opened = bool(resume), False
        if resume:
            self._load_state()
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            save_config(cfg, self.out / "config.yaml")

    # ------------------------------------------------------------------ setup

    def _load_start(self, start) -> None:
        """``train.init``'s weights; keys the start lacks are allowed only under the model's
        ``new_modules()`` prefixes (modules that start as the identity), and are logged."""
        new = tuple(getattr(self.model, "new_modules", lambda: ())())
        missing, unexpected = self.model.load_state_dict(start.state_dict(), strict=False)
        bad = [k for k in missing if not k.startswith(new)]  # startswith(()) is False: no prefix allowed
        if bad or unexpected:
            raise RuntimeError(f"Error(s) in loading state_dict: missing {bad[:4]}, unexpected {unexpected[:4]}")
        if missing:
            self.init_note = f"train.init: {len(missing)} tensors of {', '.join(new)} start fresh (identity)"

    def _init_distributed(self) -> None:
        import torch.distributed as dist

        local = int(os.environ.get("LOCAL_RANK", "0"))
        if torch.cuda.is_available():
            torch.cuda.set_device(local)
            self.device = torch.device("cuda", local)
            backend = "nccl"
        else:
            self.device = torch.device("cpu")
            backend = "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)

    def _data_roots(self) -> list[str]:
        d = self.cfg.data
        if d.datasets:
            return list(d.datasets)
        from astrofeat.world.job import render_dataset

        # a synthetic world instead of files: render it once (the job resumes if killed)
        root = self.out / "data"
        if self.is_main and not (root / "dataset.json").is_file():
            render_dataset(root, d.render)
        self._barrier()
        return [str(root)]

    def _build_data(self) -> None:
        d, t = self.cfg.data, self.cfg.train
        roots = self._data_roots()
        val_roots = list(d.val_datasets) or roots
        self.datasets_used = roots
        val_crop = d.val_crop or d.crop
        if self.teacher is None:
            self.train_set = PairTrainingSet(roots, "train", d.augment, d.crop, t.seed, d.homography_pairs,
                                             d.hard_light_repeat)
        elif self.cfg.distill.bank:
            self.train_set = self._bank(roots)
        else:
            self.train_set = SingleImageSet(roots, "train", d.augment, d.crop, t.seed, train=True)
        pair_weight = float(getattr(self.loss.config, "pair_weight", 0.0) or 0.0)
        self.pair_views = bool(pair_weight)  # the student also runs on image 2 of a pair bank's entries
        if pair_weight and not (self.cfg.distill.bank and self.train_set.manifest.get("pairs")):
            raise ValueError(f"loss.config.pair_weight={pair_weight} reads image 2 of a pair bank: set distill.bank "
                             f"to one built with `astrofeat distill-bank --pairs` (got "
                             f"{self.cfg.distill.bank or 'no bank'})")
        self.val_pairs = self.val_images = None
        if self.is_main:
            try:
                self.val_pairs = PairValidationSet(val_roots, "val", d.augment, val_crop, d.val_max)
            except ValueError:
                if self.teacher is None:
                    raise
            if self.teacher is not None:
                self.val_images = SingleImageSet(val_roots, "val", d.augment, val_crop, t.seed, train=False,
                                                 max_images=d.val_max)

    def _bank(self, roots: list[str]):
        """The config's teacher bank, checked against this run: same teacher weights, crop, data, augmentation (the
        student's own photometry aside: it is drawn as the bank is read)."""
        from dataclasses import asdict

        from astrofeat.train.teacher_bank import TeacherBankSet, crop_augment

        d = self.cfg.data
        bank = TeacherBankSet(self.cfg.distill.bank, d.augment, self.cfg.train.seed)
        m, where = bank.manifest, Path(self.cfg.distill.bank) / "bank.json"
        wrong = [name for name, ok in (("teacher weights", m["teacher_sha256"] == self.teacher_sha256),
                                       ("data.crop", m["crop"] == d.crop),
                                       ("data.datasets", m["datasets"] == [str(r) for r in roots]),
                                       ("data.augment", crop_augment(m["augment"]) == crop_augment(asdict(d.augment))))
                 if not ok]
        if wrong:
            raise ValueError(f"{where}: the bank was built with other {', '.join(wrong)} than this run's config")
        return bank

    def _loader(self) -> DataLoader:
        d, t = self.cfg.data, self.cfg.train
        sampler = StreamSampler(t.batch, t.steps, self.step, self.rank, self.world_size)
        return DataLoader(self.train_set, batch_sampler=sampler, num_workers=d.workers, collate_fn=collate,
                          worker_init_fn=worker_init_fn, persistent_workers=False,
                          pin_memory=self.device.type == "cuda",
                          generator=torch.Generator().manual_seed(t.seed))  # leaves the global RNG alone

    def _autocast(self):
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.device, non_blocking=True)
        return x.contiguous(memory_format=torch.channels_last) if self.cfg.runtime.channels_last else x

    # ------------------------------------------------------------------ state

    def _state_doc(self) -> dict:
        return {"step": self.step, "skipped": self.skipped, "best": self.best, "best_mscore": self.best_mscore,
                "wall_time_s": self.wall_time, "world_size": self.world_size, "config": to_dict(self.cfg),
                "teacher_sha256": self.teacher_sha256, "reference_sha256": self.reference_sha256}

    def save(self) -> None:
        """Write ``last/`` (weights, meta, trainer state) atomically; rank 0 only."""
        if not self.is_main:
            return
        from astrofeat.models.registry import save_checkpoint

        last = self.out / "last"
        save_checkpoint(self.model, last, self._meta())
        tensors = {"model": self.model.state_dict(), "loss": self.loss.state_dict(),
                   "optimizer": self.optimizer.state_dict()}
        save_trainer_state(last, self._state_doc(), tensors)  # written last: resume reads only this

    def keep(self) -> None:
        """Write the weights alone to ``steps/step_N`` (train.keep_every); rank 0 only."""
        if not self.is_main:
            return
        from astrofeat.models.registry import save_checkpoint

        save_checkpoint(self.model, self.out / "steps" / f"step_{self.step}", self._meta())

    def _meta(self, metrics: dict | None = None) -> dict:
        cfg = self.cfg
        return {"training": {"config": to_dict(cfg), "wall_time_s": round(self.wall_time, 1),
                             "hardware": hardware_description(self.device), "bf16": self.bf16,
                             "world_size": self.world_size, "skipped_steps": self.skipped,
                             "batch": cfg.train.batch, "crop": cfg.data.crop, "seed": cfg.train.seed},
                "data": {"datasets": self.datasets_used, "val_datasets": list(cfg.data.val_datasets)
                         or self.datasets_used, "teacher": cfg.distill.teacher or None},
                "steps": self.step, "metrics": metrics if metrics is not None else self.best.get("metrics", {})}

    def _load_state(self) -> None:
        doc, tensors = load_trainer_state(self.out / "last")
        path = self.out / "last" / STATE_FILE
        check_resumable(doc, path, self.cfg, self.teacher_sha256, self.world_size, self.reference_sha256)
        self.model.load_state_dict(tensors["model"])
        self.loss.load_state_dict(tensors["loss"])
        self.optimizer.load_state_dict(tensors["optimizer"])  # moves moments to the parameters' device
        self.step, self.skipped = int(doc["step"]), int(doc["skipped"])
        self.best, self.wall_time = doc.get("best") or {}, float(doc.get("wall_time_s", 0.0))
        self.best_mscore = doc.get("best_mscore") or {}
        if self.step > self.cfg.train.steps:
            raise ValueError(f"{path}: already at step {self.step}, beyond train.steps={self.cfg.train.steps}")

    # ------------------------------------------------------------------ steps

    def _frozen(self, name: str):
        """``(network, weights sha256)``: ``name`` loaded in eval mode without gradients, for a teacher or
        an anchor; the fingerprint lets a resume refuse a name whose weights changed since."""
        from astrofeat.models.registry import load, weights_fingerprint

        net = load(name, device=self.device).eval()
        for p in net.parameters():
            p.requires_grad_(False)
        sha = weights_fingerprint(net)
        if self.cfg.runtime.channels_last:
            net = net.to(memory_format=torch.channels_last)
        return net, sha

    def _reference(self, cfg):
        """The frozen start network (``train.init``) whose detection maps a DISK ``anchor_weight`` holds
        the run near, and its fingerprint; read again on a resume, so the anchor stays where the run began.
        ``(None, None)`` when unused."""
        if float(getattr(self.loss.config, "anchor_weight", 0.0) or 0.0) <= 0:
            return None, None
        if not cfg.train.init:
            raise ValueError("loss.config.anchor_weight > 0 holds the detections near the start network's: "
                             "set train.init to it")
        ref, sha = self._frozen(cfg.train.init)
        if ref.arch_name != self.model.arch_name:
            raise ValueError(f"loss.config.anchor_weight: train.init {cfg.train.init} holds a {ref.arch_name}, "
                             f"not a {self.model.arch_name}")
        return ref, sha

    def _forward_loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        t = self.step
        if self.teacher is None:
            x = self._prepare(torch.cat([batch["image1"], batch["image2"]]))
            aflow = batch["aflow"].to(self.device, non_blocking=True)
            with self._autocast():
                out = self.net(x)
            reference = None
            if self.reference is not None:
                with torch.no_grad(), self._autocast():
                    reference = self.reference(x)["det"]
            b = aflow.shape[0]
            out1 = {k: v[:b] for k, v in out.items()}
            out2 = {k: v[b:] for k, v in out.items()}
            return call_loss(self.loss, out1, out2, aflow, step=t, generator=self.generator, reference=reference)
        if "cell_des" in batch:  # a teacher bank: the teacher's cell targets were computed beforehand
            t_out = {k: batch[k].to(self.device, non_blocking=True) for k in CELL_TARGET_KEYS}
        else:
            with torch.no_grad(), self._autocast():
                t_out = self.teacher(self._prepare(batch["teacher"]))
        pair = None
        if self.pair_views:
            # a pair bank: image 2 runs in the same batch (both are ordinary images for the norm statistics)
            b = batch["student"].shape[0]
            with self._autocast():
                both = self.net(self._prepare(torch.cat([batch["student"], batch["student2"]])))
            s_out = {k: v[:b] for k, v in both.items()}
            pair = {k: v[b:] for k, v in both.items()}
            pair["flow"] = batch["cell_flow"].to(self.device, non_blocking=True)
        else:
            with self._autocast():
                s_out = self.net(self._prepare(batch["student"]))
        return call_loss(self.loss, s_out, t_out, step=t, view=self._scale_view(batch["student"]), pair=pair,
                         shift=self._shift_view(batch["student"]))

    def _scale_view(self, image: torch.Tensor) -> dict | None:
        """The student's outputs on its images resized by s ~ U[scale_views, 1] (one s per step, from the
        step's seeded generator; sides rounded to the network's size multiple), or None when off."""
        low = float(getattr(self.loss.config, "scale_views", 0.0) or 0.0)
        if not low:
            return None
        s = low + (1.0 - low) * float(torch.rand((), generator=self.generator))
        m = int(getattr(self.model, "size_multiple", 8))
        h, w = image.shape[-2:]
        size = (max(2 * m, round(h * s / m) * m), max(2 * m, round(w * s / m) * m))
        view = image if size == (h, w) else F.interpolate(image, size=size, mode="bilinear", antialias=True,
                                                          align_corners=False)
        n = int(getattr(self.loss.config, "shift_views", 0) or 0)
        offset = None
        if n:  # content at (x, y) moves to (x + dx, y + dy), edges replicated; the peaks move as much
            dx, dy = (int(v) for v in torch.randint(-n, n + 1, (2,), generator=self.generator))
            view = shift_image(view, dx, dy)
            offset = torch.tensor([2.0 * dx / size[1], 2.0 * dy / size[0]])  # grid units (align_corners=False)
        with self._autocast(), frozen_norm_statistics(self.model):
            out = self.net(self._prepare(view))
        if offset is not None:
            out = {**out, "offset": offset.to(out["des"].device)}
        return out

    def _shift_view(self, image: torch.Tensor) -> dict | None:
        """The student's outputs on its images translated by whole pixels (dx, dy) uniform in [-n, n] per axis (one
        draw per step from the seeded generator; loss.config.shift_consistency_px), or None when off."""
        if not float(getattr(self.loss.config, "shift_consistency", 0.0) or 0.0):
            return None
        n = int(self.loss.config.shift_consistency_px)
        dx, dy = (int(v) for v in torch.randint(-n, n + 1, (2,), generator=self.generator))
        with self._autocast(), frozen_norm_statistics(self.model):
            out = self.net(self._prepare(shift_image(image, dx, dy)))
        return {**out, "dx": dx, "dy": dy}

    def _all_finite(self, flag: bool) -> bool:
        if self.world_size == 1:
            return flag
        import torch.distributed as dist

        f = torch.tensor(1.0 if flag else 0.0, device=self.device)
        dist.all_reduce(f, op=dist.ReduceOp.MIN)
        return bool(f.item() > 0)

    def _sync_loss_grads(self) -> None:
        """Average the gradients of the loss's own parameters (eq. 13's w1, w2) over ranks; DDP only
        averages the network's."""
        if self.world_size == 1:
            return
        import torch.distributed as dist

        for p in self.loss.parameters():
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= self.world_size

    def train_step(self, batch: dict) -> dict:
        """One optimiser step on ``batch``; a non-finite loss or gradient skips the update."""
        seed = step_seed(self.cfg.train.seed, self.rank, self.step)
        self.generator.manual_seed(seed)
        torch.manual_seed(seed)
        self.optimizer.zero_grad(set_to_none=True)
        total, terms = self._forward_loss(batch)
        finite = bool(torch.isfinite(total.detach()))
        grad_norm = math.nan
        if finite or self.world_size > 1:
            total.backward()  # under DDP every rank must join the gradient all-reduce
            params = [p for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None]
            clip = self.cfg.train.grad_clip if self.cfg.train.grad_clip > 0 else float("inf")
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, clip)) if params else 0.0  # norm before clipping
            finite = finite and math.isfinite(grad_norm)
        finite = self._all_finite(finite)
        lr = learning_rate(self.cfg.train, self.step)
        if finite:
            self._sync_loss_grads()
            for g in self.optimizer.param_groups:
                g["lr"] = lr
            self.optimizer.step()
        else:
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped += 1
        terms = {"loss": float(total.detach()), **{k: float(v) for k, v in terms.items()},
                 "grad_norm": grad_norm, "lr": lr, "skipped": 0 if finite else 1}
        return terms

    # ------------------------------------------------------------------ validation

    def validate(self) -> dict:
        """Validation metrics at the current step (rank 0)."""
        metrics: dict = {}
        vb = max(1, min(self.cfg.train.batch, 8))
        if self.val_pairs is not None:
            metrics.update(pair_m_score(self.model, self.val_pairs, self.device, vb, self._autocast, self._prepare))
        if self.val_images is not None:
            metrics.update(distill_loss(self.model, self.teacher, self.loss, self.val_images, self.device, self.step,
                                        vb, self._autocast, self._prepare))
        return metrics

    @property
    def selection_metric(self) -> str:
        """The metric that picks ``best/``: M-Score for HAFE, the negated loss for LAFE (sec. V-A)."""
        return "neg_val_loss" if self.teacher is not None else "m_score"

    def _after_validation(self, metrics: dict, logs: dict) -> None:
        from astrofeat.models.registry import save_checkpoint

        key = self.selection_metric
        value = metrics.get(key, -math.inf)
        logs["val"].write({"step": self.step, **metrics})
        if logs["tb"] is not None:
            for k, v in metrics.items():
                if math.isfinite(v):  # e.g. MMA is NaN without matches
                    logs["tb"].add_scalar(f"val/{k}", v, self.step)
        if not self.best or value > self.best.get("value", -math.inf):
            self.best = {"metric": key, "value": value, "step": self.step, "metrics": metrics}
            save_checkpoint(self.model, self.out / "best", self._meta(metrics))
        m = metrics.get("m_score", -math.inf)
        if key != "m_score" and math.isfinite(m) and m > self.best_mscore.get("value", -math.inf):
            # the loss keeps falling after the M-Score levels off (docs/training.md): keep that peak too
            self.best_mscore = {"metric": "m_score", "value": m, "step": self.step, "metrics": metrics}
            save_checkpoint(self.model, self.out / "best_mscore", self._meta(metrics))
        if self.on_validation is not None:
            self.on_validation(self.step, metrics)

    # ------------------------------------------------------------------ the loop

    def fit(self, until: int | None = None) -> dict:
        """Train to ``train.steps`` (or stop after step ``until``), validating and checkpointing on the
        way; SIGINT/SIGTERM finish the current step, save and stop. Returns a summary dict."""
        t_cfg = self.cfg.train
        stop = min(t_cfg.steps, until) if until is not None else t_cfg.steps
        logs = self._open_logs()
        interrupted = StopFlag(escalate=False)  # a step in progress finishes, is saved, then the loop ends
        bar = None
        if self.is_main and self.cfg.runtime.progress:
            from tqdm import tqdm

            bar = tqdm(total=t_cfg.steps, initial=self.step, desc=self.cfg.name, dynamic_ncols=True)
        consecutive = 0
        t_last = time.perf_counter()
        self.model.train()
        try:
            with interrupted:
                loader = iter(self._loader()) if self.step < stop else iter(())
                while self.step < stop and not interrupted:
                    t0 = time.perf_counter()
                    batch = next(loader)
                    t1 = time.perf_counter()
                    terms = self.train_step(batch)
                    self.step += 1
                    now = time.perf_counter()
                    self.wall_time += now - t_last
                    t_last = now
                    terms.update(data_s=t1 - t0, step_s=now - t1)
                    consecutive = consecutive + 1 if terms["skipped"] else 0
                    if terms["skipped"] and self.is_main:
                        logs["events"].write({"step": self.step, "event": "skipped non-finite loss or gradient",
                                              "loss": terms["loss"], "grad_norm": terms["grad_norm"]})
                    if consecutive >= t_cfg.max_nonfinite:
                        self.save()
                        raise RuntimeError(f"{consecutive} consecutive non-finite steps up to step {self.step}; "
                                           f"stopped (see {self.out / 'events.csv'})")
                    if self.on_step is not None:
                        self.on_step(self.step, terms)
                    if self.is_main:
                        self._log_step(terms, logs, bar)
                        if self.step % t_cfg.val_every == 0 or self.step == t_cfg.steps:
                            self._after_validation(self.validate(), logs)
                        if self.step % t_cfg.checkpoint_every == 0 or self.step == stop or interrupted:
                            self.save()
                        if t_cfg.keep_every and self.step % t_cfg.keep_every == 0:
                            self.keep()
                    self._barrier()
        finally:
            if bar is not None:
                bar.close()
            if logs["tb"] is not None:
                logs["tb"].close()
        return {"step": self.step, "skipped": self.skipped, "best": self.best, "wall_time_s": self.wall_time,
                "out": str(self.out), "interrupted": bool(interrupted)}

    def _open_logs(self) -> dict:
        """CSV logs and the TensorBoard writer. The first ``fit`` of a fresh run starts new CSVs; the
        first of a resumed run drops rows a killed run wrote after its checkpoint."""
        if not self.is_main:
            return {"tb": None}
        self.out.mkdir(parents=True, exist_ok=True)
        first, self._logs_opened = not self._logs_opened, True
        if first and not self._resumed:
            for name in ("train.csv", "val.csv", "events.csv"):
                (self.out / name).unlink(missing_ok=True)
        cut = self.step if first and self._resumed else None
        logs = {name: CsvLog(self.out / f"{name}.csv", cut) for name in ("train", "val", "events")}
        if first and self._resumed:
            logs["events"].write({"step": self.step, "event": "resumed", "loss": "", "grad_norm": ""})
        if first and not self._resumed and self.init_note:
            logs["events"].write({"step": 0, "event": self.init_note, "loss": "", "grad_norm": ""})
        logs["tb"] = summary_writer(self.out / "tb")
        return logs

    def _log_step(self, terms: dict, logs: dict, bar) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{terms['loss']:.4f}", s=f"{terms['step_s']:.2f}")
        if self.step % self.cfg.train.log_every == 0 or self.step == 1:
            logs["train"].write({"step": self.step, "wall_time_s": round(self.wall_time, 2), **terms})
            if logs["tb"] is not None:
                for k, v in terms.items():
                    if math.isfinite(v):
                        logs["tb"].add_scalar(f"train/{k}", v, self.step)

    def _barrier(self) -> None:
        if self.world_size > 1:
            import torch.distributed as dist

            dist.barrier()


def shift_image(image: torch.Tensor, dx: int, dy: int) -> torch.Tensor:
    """``image (B, C, H, W)`` translated by whole pixels: output (x, y) = input (x - dx, y - dy), the edge rows and
    columns replicated into what the shift uncovers."""
    h, w = image.shape[-2:]
    padded = F.pad(image, (max(dx, 0), max(-dx, 0), max(dy, 0), max(-dy, 0)), mode="replicate")
    y0, x0 = max(-dy, 0), max(-dx, 0)
    return padded[..., y0:y0 + h, x0:x0 + w]


@contextlib.contextmanager
def frozen_norm_statistics(model: torch.nn.Module):
    """Batch norm layers normalise with the batch's statistics (train mode) but leave their running
    statistics alone: a second view of other statistics (a resized image) must not move what evaluation
    normalises with (a scale-view run that let them move fell from 13.6 to 9.8 % validation M-Score in
    750 steps)."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [(m.momentum, m.num_batches_tracked.clone() if m.num_batches_tracked is not None else None)
             for m in norms]
    for m in norms:
        m.momentum = 0.0
    try:
        yield
    finally:
        for m, (momentum, tracked) in zip(norms, saved):
            m.momentum = momentum
            if tracked is not None:
                m.num_batches_tracked.copy_(tracked)


def train(cfg: TrainConfig, out: str | Path, resume: bool = False, until: int | None = None, **callbacks) -> dict:
    """Build a :class:`Trainer` and run it; the summary is also written to ``out/summary.json``."""
    trainer = Trainer(cfg, out, resume=resume, **callbacks)
    summary = trainer.fit(until=until)
    if trainer.is_main:
        atomic_write_text(Path(out) / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
    return summary


__all__ = ["Trainer", "train"]
