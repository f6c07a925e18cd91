"""PyTorch datasets over pair datasets (format v1) with the augmentation of sec. III-C.

Reproducibility scheme. A training set is read as an endless *stream*: sample number ``n`` (0, 1,
2, ...) is pair ``perm_e[n % N]`` of epoch ``e = n // N``, where ``perm_e`` is a permutation drawn
from ``(seed, e)``, and its augmentation draws from ``np.random.default_rng((seed, n))``. A sample
therefore depends on ``(seed, n)`` only: not on the worker that builds it, the number of workers or
what ran before, so two workers never repeat each other's augmentations and a resumed run sees
exactly the samples an uninterrupted one would. :class:`StreamSampler` hands step ``t`` of rank
``r`` the sample numbers ``(t * world + r) * batch + j``. :func:`worker_init_fn` additionally gives
each worker its own seed for numpy's and Python's global generators (used by nothing here, but by
anything a user plugs in).
"""
from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from astrofeat.data.augment import (AugmentConfig, PairAugmenter, SingleImageAugmenter, synthetic_pair,
                                    validation_pair, validation_single)
from astrofeat.dataset.format import SPLITS, PairDataset, PairRecord



def open_datasets(datasets) -> list[PairDataset]:
    """One or several datasets (objects or root paths) as a list of :class:`PairDataset`."""
    if isinstance(datasets, (PairDataset, str, Path)):
        datasets = [datasets]
    out = [d if isinstance(d, PairDataset) else PairDataset(d) for d in datasets]
    if not out:
        raise ValueError("datasets: at least one pair dataset is needed")
    return out


def image_splits(ds: PairDataset) -> dict[str, str]:
    """Split of every image: ``test`` if it appears in a test pair, else ``val`` if in a validation
    pair, else ``train`` (images in no pair are training images). Held-out images never train."""
    split = {i: "train" for i in ds.images}
    for p in ds.pairs:
        for im in (p.image1, p.image2):
            if p.split == "test" or (p.split == "val" and split.get(im) != "test"):
                split[im] = p.split
    return split


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split: {split!r} is not one of {SPLITS}")


def _rng(seed: int, n: int) -> np.random.Generator:
    return np.random.default_rng((int(seed), int(n)))


@dataclass(frozen=True)
class _Source:
    dataset: int
    pair: PairRecord | None   # None: a synthetic pair made from ``image`` by H_rnd
    image: str


class _Stream:
    """Sample number -> source index, a fresh permutation per epoch (cached, per process)."""

    def __init__(self, size: int, seed: int):
        self.size, self.seed = size, seed
        self._epoch, self._perm = -1, None

    def __call__(self, n: int) -> int:
        if n < 0:
            raise IndexError(f"sample number must be >= 0, got {n}")
        epoch = n // self.size
        if epoch != self._epoch:
            self._perm = np.random.default_rng((self.seed, 1 << 30, epoch)).permutation(self.size)
            self._epoch = epoch
        return int(self._perm[n % self.size])


class PairTrainingSet(Dataset):
    """Augmented training pairs (sec. III-C) from one or several pair datasets.

    ``set[n]`` for any sample number ``n >= 0`` (``n >= len(set)`` reads later epochs) returns
    ``dict(image1 (1, c, c), image2 (1, c, c) float32 in [0, 1], aflow (c, c, 2) float32 in crop-2
    pixels, NaN = none, index (): n)``.

    Args:
        datasets: pair dataset(s) or their roots.
        split: which pairs of ``pairs.csv`` to use.
        augment: the augmentation hyperparameters.
        crop: square crop size c in pixels (paper: 224).
        seed: stream seed (see the module docstring).
        homography_pairs: also make one synthetic pair by ``H_rnd`` (eq. 14) from every image of this
            split that belongs to no pair, as sec. III-C does for data without pairs.
        hard_light_repeat: each pair whose light change is sec. V-B's 'hard' (:meth:`PairRecord.hard_light`)
            stands this many times in an epoch (1 = every pair once), to give light robustness more
            of the steps.
        scale_range: image 2 also scaled by a factor log-uniform in [1/scale_range, scale_range] after sec.
            III-C's step 2 brought the pair to one scale (:class:`~astrofeat.data.augment.PairAugmenter`; 1 = the
            paper's pipeline): pairs with a scale change, for a pair bank.
    """

    def __init__(self, datasets, split: str = "train", augment: AugmentConfig | None = None, crop: int = 224,
                 seed: int = 0, homography_pairs: bool = True, hard_light_repeat: int = 1, scale_range: float = 1.0):
        _check_split(split)
        if int(hard_light_repeat) != hard_light_repeat or hard_light_repeat < 1:
            raise ValueError(f"hard_light_repeat must be an integer >= 1, got {hard_light_repeat!r}")
        hard_light_repeat = int(hard_light_repeat)
        self.datasets = open_datasets(datasets)
        self.cfg = (augment or AugmentConfig()).check()
        self.augmenter = PairAugmenter(self.cfg, crop, scale_range)
        self.crop, self.seed, self.split = int(crop), int(seed), split
        self.sources: list[_Source] = []
        for d, ds in enumerate(self.datasets):
            self.sources += [_Source(d, p, p.image1) for p in ds.split(split)
                             for _ in range(hard_light_repeat if p.hard_light() else 1)]
            if homography_pairs:
                paired = {im for p in ds.pairs for im in (p.image1, p.image2)}
                splits = image_splits(ds)
                self.sources += [_Source(d, None, i) for i in ds.images if i not in paired and splits[i] == split]
        if not self.sources:
            roots = ", ".join(str(ds.root) for ds in self.datasets)
            raise ValueError(f"{roots}: no {split!r} pairs (and no unpaired images for synthetic pairs)")
        self._stream = _Stream(len(self.sources), self.seed)

    def __len__(self) -> int:
        return len(self.sources)

    def __getitem__(self, n: int) -> dict[str, torch.Tensor]:
        src = self.sources[self._stream(int(n))]
        rng = _rng(self.seed, n)
        ds = self.datasets[src.dataset]
        image1 = ds.image(src.image)
        if src.pair is None:
            image2, flow, _ = synthetic_pair(image1, rng, self.cfg)
        else:
            image2, flow = ds.image(src.pair.image2), ds.flow(src.pair)
        a = self.augmenter(image1, image2, flow, rng)
        return {"image1": torch.from_numpy(a.image1)[None], "image2": torch.from_numpy(a.image2)[None],
                "aflow": torch.from_numpy(a.aflow), "index": torch.tensor(int(n))}


class PairValidationSet(Dataset):
    """Deterministic validation pairs (sec. III-C: resize, correspondence-maximising crops, nothing
    random); ``max_pairs > 0`` keeps a fixed, seed-0 subset. Items as :class:`PairTrainingSet`'s,
    plus ``name`` (str). Preprocessed once and kept in memory (c x c crops are small)."""

    def __init__(self, datasets, split: str = "val", augment: AugmentConfig | None = None, crop: int = 224,
                 max_pairs: int = 0):
        _check_split(split)
        self.datasets = open_datasets(datasets)
        self.cfg = (augment or AugmentConfig()).check()
        self.crop = int(crop)
        pairs = [(d, p) for d, ds in enumerate(self.datasets) for p in ds.split(split)]
        if not pairs:
            raise ValueError(f"{', '.join(str(ds.root) for ds in self.datasets)}: no {split!r} pairs to validate on")
        if 0 < max_pairs < len(pairs):
            keep = np.sort(np.random.default_rng(0).permutation(len(pairs))[:max_pairs])
            pairs = [pairs[i] for i in keep]
        self.pairs = pairs
        self._items: dict[int, dict] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> dict:
        if i not in self._items:
            d, p = self.pairs[i]
            ds = self.datasets[d]
            a = validation_pair(ds.image(p.image1), ds.image(p.image2), ds.flow(p), self.cfg, self.crop)
            self._items[i] = {"image1": torch.from_numpy(a.image1)[None], "image2": torch.from_numpy(a.image2)[None],
                              "aflow": torch.from_numpy(a.aflow), "index": torch.tensor(i),
                              "name": f"{ds.name}/{p.name}"}
        return self._items[i]


class SingleImageSet(Dataset):
    """Single images for LAFE distillation (sec. III-C's six-step pipeline), every image of the
    dataset(s) whose :func:`image_splits` split is ``split`` (including images in no pair).

    ``train=True``: ``set[n]`` for any sample number ``n >= 0`` returns ``dict(teacher (1, c, c),
    student (1, c, c) float32, index)``, the student's copy with its own gain and noise.
    ``train=False``: the deterministic validation image (resize + central crop) as both, for
    ``n < len(set)``; ``max_images > 0`` keeps a fixed subset.
    """

    def __init__(self, datasets, split: str = "train", augment: AugmentConfig | None = None, crop: int = 448,
                 seed: int = 0, train: bool = True, max_images: int = 0):
        _check_split(split)
        self.datasets = open_datasets(datasets)
        self.cfg = (augment or AugmentConfig()).check()
        self.augmenter = SingleImageAugmenter(self.cfg, crop)
        self.crop, self.seed, self.train = int(crop), int(seed), bool(train)
        self.images = [(d, i) for d, ds in enumerate(self.datasets) for i, s in image_splits(ds).items() if s == split]
        if not self.images:
            raise ValueError(f"{', '.join(str(ds.root) for ds in self.datasets)}: no {split!r} images")
        if not train and 0 < max_images < len(self.images):
            keep = np.sort(np.random.default_rng(0).permutation(len(self.images))[:max_images])
            self.images = [self.images[i] for i in keep]
        self._stream = _Stream(len(self.images), self.seed)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, n: int) -> dict[str, torch.Tensor]:
        if self.train:
            d, image_id = self.images[self._stream(int(n))]
            a = self.augmenter(self.datasets[d].image(image_id), _rng(self.seed, n))
            return {"teacher": torch.from_numpy(a.teacher)[None], "student": torch.from_numpy(a.student)[None],
                    "index": torch.tensor(int(n))}
        d, image_id = self.images[n]
        img = torch.from_numpy(validation_single(self.datasets[d].image(image_id), self.cfg, self.crop))[None]
        return {"teacher": img, "student": img, "index": torch.tensor(int(n))}


class StreamSampler(Sampler[list[int]]):
    """Batch sampler of the sample stream: step ``t`` (``start_step <= t < steps``) of rank ``r`` gets
    sample numbers ``(t * world_size + r) * batch_size + j``, ``j < batch_size``. Ranks read disjoint
    samples like ``DistributedSampler``, and a run resumed at step ``t`` continues the same stream."""

    def __init__(self, batch_size: int, steps: int, start_step: int = 0, rank: int = 0, world_size: int = 1):
        if batch_size < 1 or steps < 0 or not 0 <= start_step <= max(steps, 0) or not 0 <= rank < world_size:
            raise ValueError(f"StreamSampler: bad arguments batch_size={batch_size}, steps={steps}, "
                             f"start_step={start_step}, rank={rank}, world_size={world_size}")
        self.batch_size, self.steps, self.start_step = batch_size, steps, start_step
        self.rank, self.world_size = rank, world_size

    def __len__(self) -> int:
        return self.steps - self.start_step

    def __iter__(self) -> Iterator[list[int]]:
        b = self.batch_size
        for t in range(self.start_step, self.steps):
            first = (t * self.world_size + self.rank) * b
            yield list(range(first, first + b))


def worker_init_fn(worker_id: int) -> None:
    """Give each DataLoader worker its own seed for numpy's and Python's global generators, derived
    from the worker's torch seed (the loader's base seed + worker id).

    Workers also ignore SIGINT and SIGTERM: Ctrl-C, Slurm or ``kill -- -PGID`` signal the whole
    process group, and a worker that died of it made the trainer raise before it could save. The
    trainer finishes its step, saves and shuts the loader down (workers also exit when it dies)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    seed = torch.initial_seed() % 2 ** 32
    np.random.seed(seed)
    random.seed(seed)


def collate(items: list[dict]) -> dict:
    """Stack tensors, keep strings as lists."""
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out
