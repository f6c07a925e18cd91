"""The in-training validation number of any model: M-Score on a training config's validation pairs.

A fine-tuning run validates only the steps it trained; this scores its start (a peer such as
``disk-orig``, a shipped name, or any checkpoint) on exactly the same pairs, with the same code
(:func:`astrofeat.train.validation.pair_m_score`), so "did fine-tuning help on validation" has a
step-0 answer.

    python tools/val_score.py configs/hafe_disk_ft.yaml disk-orig runs/hafe_disk_ft/best
"""
from __future__ import annotations

import argparse
import json

import torch

from astrofeat.data.torch_datasets import PairValidationSet
from astrofeat.models.registry import load
from astrofeat.train.config import load_train_config
from astrofeat.train.validation import pair_m_score


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", help="training config (its data.* settings pick the validation pairs)")
    ap.add_argument("models", nargs="+", help="peer or shipped names, or checkpoint folders")
    ap.add_argument("--override", action="append", default=[], help="config override, e.g. data.val_max=8")
    args = ap.parse_args()

    cfg = load_train_config(args.config, args.override)
    d = cfg.data
    pairs = PairValidationSet(d.val_datasets or d.datasets, "val", d.augment, d.val_crop or d.crop, d.val_max)
    for spec in args.models:
        model = load(spec)
        scores = pair_m_score(model, pairs, torch.device("cpu"), batch=max(1, min(cfg.train.batch, 8)))  # the trainer's validation batch
        print(json.dumps({"model": spec, "pairs": len(pairs), **{k: round(v, 5) for k, v in scores.items()}}))


if __name__ == "__main__":
    main()
