"""The in-training validation number of any model: M-Score on a training config's validation pairs.

A fine-tuning run validates only the steps it trained; this scores its start (a peer such as
``disk-orig``, a shipped name, or any checkpoint) on exactly the same pairs, with the same code
(:func:`astrofeat.train.validation.pair_m_score`), so "did fine-tuning help on validation" has a
step-0 answer.

    python tools/val_score.py configs/hafe_disk_ft.yaml disk-orig runs/hafe_disk_ft/best

``--swap STUDENT TEACHER`` also scores the two mixtures, keypoints of one with descriptors of the other
(the coarse descriptor map is read bilinearly at each keypoint, as extraction does), which tells whether
a distilled student lags its teacher in detection or in description:

    python tools/val_score.py configs/lafe_ft_nce.yaml --swap runs/lafe_ft_nce/best checkpoints/hafe_disk_ft_s200

``--cells`` (with ``--swap``) splits detection further, per 8x8 cell of the student: every cell keeps one
candidate, scored by one model's cell maximum and placed at the other model's cell maximum, all with the
student's descriptors — whether the student loses in *which* cells it picks or *where* in them:

    python tools/val_score.py configs/lafe_ft_nce.yaml --swap lafe checkpoints/hafe_disk_ft_s200 --cells

``--far R`` scores only the validation pairs whose camera distance changes by more than ``R`` (all of them, not
``data.val_max``'s subset): where the student fails the held-out far pairs, on pairs no test uses.

``--pool K`` also scores each named model with its descriptor map averaged over K x K cells and read back
bilinearly at the keypoints, as a stride-K head would be read: what a coarser descriptor map costs a model
whose own map is finer (a stride-1 teacher against a stride-8 student):

    python tools/val_score.py configs/lafe_ft_nce.yaml checkpoints/hafe_disk_c224h3_s100 --pool 8 --pool 4
"""
from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F

from astrofeat.data.torch_datasets import PairValidationSet
from astrofeat.models.registry import load
from astrofeat.train.config import load_train_config
from astrofeat.train.validation import pair_m_score


class Mixture(torch.nn.Module):
    """``det``/``qlt`` of ``keypoints``, ``des`` of ``descriptors`` upsampled to stride 1 (bilinear with the
    pixel-centre convention of :func:`astrofeat.extract.detect.bilinear_cells`, unit length)."""

    stride = 1

    def __init__(self, keypoints: torch.nn.Module, descriptors: torch.nn.Module) -> None:
        super().__init__()
        self.keypoints, self.descriptors = keypoints, descriptors
        self.size_multiple = max(int(getattr(m, "size_multiple", getattr(m, "stride", 1)))
                                 for m in (keypoints, descriptors))

    def forward(self, x: torch.Tensor) -> dict:
        k, d = self.keypoints(x), self.descriptors(x)
        des = d["des"].float()
        if des.shape[-2:] != x.shape[-2:]:
            des = F.interpolate(des, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return {"des": F.normalize(des, dim=1), "det": k["det"], "qlt": k["qlt"]}


class Pooled(torch.nn.Module):
    """``model`` with its descriptor map averaged over ``k x k`` cells (stride k), then read as :class:`Mixture`."""

    stride = 1

    def __init__(self, model: torch.nn.Module, k: int) -> None:
        super().__init__()
        self.model, self.k = model, k
        self.size_multiple = max(k, int(getattr(model, "size_multiple", getattr(model, "stride", 1))))

    def forward(self, x: torch.Tensor) -> dict:
        out = self.model(x)
        des = out["des"].float()
        if des.shape[-2:] != x.shape[-2:]:
            des = F.interpolate(des, size=x.shape[-2:], mode="bilinear", align_corners=False)
        des = F.avg_pool2d(des, self.k)  # (B, D, H/k, W/k)
        des = F.interpolate(des, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return {"des": F.normalize(des, dim=1), "det": out["det"], "qlt": out["qlt"]}


class Memo(torch.nn.Module):
    """A model whose outputs are remembered per input (the mixtures below run the teacher once per batch)."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model, self.cache = model, {}
        self.stride = getattr(model, "stride", 1)
        self.size_multiple = getattr(model, "size_multiple", self.stride)

    def forward(self, x: torch.Tensor) -> dict:
        key = (tuple(x.shape), float(x.double().sum()), float((x.double() ** 2).sum()))
        if key not in self.cache:
            self.cache[key] = self.model(x)
        return self.cache[key]


class CellMixture(torch.nn.Module):
    """One candidate per ``cell x cell`` cell: the cell maximum of ``score``'s det * qlt, placed at ``place``'s
    cell maximum; descriptors of ``descriptors`` (upsampled as :class:`Mixture`)."""

    stride = 1

    def __init__(self, score, place, descriptors, cell: int = 8) -> None:
        super().__init__()
        self.score, self.place, self.descriptors, self.cell = score, place, descriptors, cell
        self.size_multiple = max(int(getattr(m, "size_multiple", getattr(m, "stride", 1)))
                                 for m in (score, place, descriptors))

    def forward(self, x: torch.Tensor) -> dict:
        s, p = self.score(x), self.place(x)
        a = F.pixel_unshuffle((s["det"] * s["qlt"]).float(), self.cell)
        b = F.pixel_unshuffle((p["det"] * p["qlt"]).float(), self.cell)
        det = torch.zeros_like(a).scatter_(1, b.argmax(1, keepdim=True), a.amax(1, keepdim=True))
        det = F.pixel_shuffle(det, self.cell)
        des = self.descriptors(x)["des"].float()
        if des.shape[-2:] != x.shape[-2:]:
            des = F.interpolate(des, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return {"des": F.normalize(des, dim=1), "det": det, "qlt": torch.ones_like(det)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", help="training config (its data.* settings pick the validation pairs)")
    ap.add_argument("models", nargs="*", help="peer or shipped names, or checkpoint folders")
    ap.add_argument("--swap", nargs=2, metavar=("STUDENT", "TEACHER"),
                    help="score both, and keypoints of each with the other's descriptors")
    ap.add_argument("--cells", action="store_true",
                    help="with --swap: cell choice of one model and position in the cell of the other")
    ap.add_argument("--pool", type=int, action="append", default=[], metavar="K",
                    help="also score each named model with its descriptor map averaged over K x K cells")
    ap.add_argument("--far", type=float, default=None, metavar="R",
                    help="only the validation pairs whose camera distance changes by more than R (rel_distance > R; "
                         "scale-change pairs; pairs of unknown distance, e.g. real ones, are left out), of all of them "
                         "(data.val_max is ignored)")
    ap.add_argument("--override", action="append", default=[], help="config override, e.g. data.val_max=8")
    args = ap.parse_args()

    cfg = load_train_config(args.config, args.override)
    d = cfg.data
    pairs = PairValidationSet(d.val_datasets or d.datasets, "val", d.augment, d.val_crop or d.crop,
                              0 if args.far is not None else d.val_max)
    if args.far is not None:
        pairs.pairs = [(i, p) for i, p in pairs.pairs if p.rel_distance > args.far]
        if not pairs.pairs:
            ap.error(f"no validation pair has rel_distance > {args.far}")
    runs = [(spec, load(spec)) for spec in args.models]
    if args.pool:  # each model runs once per batch for its pooled variants too
        runs = [(spec, Memo(model)) for spec, model in runs]
        runs += [(f"{spec}, descriptors pooled to stride {k}", Pooled(model, k)) for k in args.pool for spec, model in runs]
    if args.swap:
        student, teacher = (load(spec).eval() for spec in args.swap)
        s_name, t_name = args.swap
        runs += [(s_name, student), (t_name, teacher),
                 (f"keypoints {s_name} + descriptors {t_name}", Mixture(student, teacher)),
                 (f"keypoints {t_name} + descriptors {s_name}", Mixture(teacher, student))]
        if args.cells:
            student, teacher = Memo(student), Memo(teacher)
            runs = [(f"cells {a} + places {b} + descriptors {s_name}", CellMixture(x, y, student))
                    for (a, x), (b, y) in (((s_name, student), (s_name, student)), ((t_name, teacher), (t_name, teacher)),
                                           ((s_name, student), (t_name, teacher)), ((t_name, teacher), (s_name, student)))]
    if not runs:
        ap.error("name at least one model, or --swap STUDENT TEACHER")
    for spec, model in runs:
        scores = pair_m_score(model, pairs, torch.device("cpu"), batch=max(1, min(cfg.train.batch, 8)))  # the trainer's validation batch
        print(json.dumps({"model": spec, "pairs": len(pairs), **{k: round(v, 5) for k, v in scores.items()}}))


if __name__ == "__main__":
    main()
