"""A teacher bank for LAFE distillation: the teacher's targets computed once, read by many steps.

On a CPU the frozen teacher's forward pass is most of a distillation step (HAFE-DISK, a U-Net, on 8
crops of 192²: 3.5 s of a 4 s step; LAFE's forward and backward: 0.45 s). With the cell detection
target and the peak descriptor target (losses/distill.py) the loss reads only what
:func:`~astrofeat.losses.distill.teacher_cell_targets` keeps of the teacher's maps, 1/64 of them, so
those can be stored. ``astrofeat distill-bank CONFIG --size N --out BANK`` runs the teacher on the
first ``N`` samples of the training stream (the same crops ``astrofeat train`` would draw, sec. III-C
steps 1-6) and writes, per sample, the teacher's crop and its cell targets; ``distill.bank: BANK`` in
the config then trains from the bank: sample ``m`` of the run reads entry ``m mod N`` (a fresh
permutation per pass) with the student's own gain and noise drawn anew, so repeated crops still
reach the student with new photometry. The geometry of the crops repeats every ``N`` samples: a
bank trades crop variety for about 6x cheaper steps.

Files in ``BANK``: ``bank.json`` (teacher path and weights SHA-256, size, crop, cell, descriptor size,
data sets, seed, augmentation, entries done) and one ``.npy`` per array (memory-mapped):
``image (N, 1, c, c) float16``, ``cell_max (N, 1, c/8, c/8) float32``, ``cell_index`` (same, uint8),
``cell_des (N, D, c/8, c/8) float16``.

A *pair bank* (``astrofeat distill-bank --pairs``; ``"pairs": true`` in ``bank.json``) draws its entries from
the HAFE pair stream instead (:class:`~astrofeat.data.torch_datasets.PairTrainingSet`: rendered pairs and
``H_rnd`` pairs, sec. III-C), runs the teacher on image 1 and also stores ``image2 (N, 1, c, c) float16`` and
``cell_flow (N, 2, c/8, c/8) float32``: where each cell's teacher peak lands in image 2 (crop-2 pixels ``x, y``;
NaN where it has no correspondence). Training then also asks the student, on image 2, for the teacher's
descriptors of image 1 (``loss.config.pair_weight``, losses/distill.py "Pair views"). Building is resumable (entries are flushed, then counted in
``bank.json``) and stops cleanly on SIGINT / SIGTERM. Loading reads arrays, never pickles.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

BANK_VERSION = 1
CELL = 8  # LAFE's stride: the student's cells


def _arrays(size: int, crop: int, dim: int, pairs: bool = False) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    h = crop // CELL
    arrays = {"image": (np.float16, (size, 1, crop, crop)), "cell_max": (np.float32, (size, 1, h, h)),
              "cell_index": (np.uint8, (size, 1, h, h)), "cell_des": (np.float16, (size, dim, h, h))}
    if pairs:
        arrays.update({"image2": (np.float16, (size, 1, crop, crop)), "cell_flow": (np.float32, (size, 2, h, h))})
    return arrays


def _manifest(cfg, roots: list[str], teacher_sha256: str, size: int, dim: int, pairs: bool = False,
              pair_scale: float = 1.0) -> dict:
    doc = {"version": BANK_VERSION, "teacher": cfg.distill.teacher, "teacher_sha256": teacher_sha256,
           "size": int(size), "crop": int(cfg.data.crop), "cell": CELL, "descriptor_dim": int(dim),
           "datasets": [str(r) for r in roots], "seed": int(cfg.train.seed), "augment": asdict(cfg.data.augment)}
    if pairs:  # absent for single-image banks, so banks built before pair banks existed still match
        doc.update({"pairs": True, "homography_pairs": bool(cfg.data.homography_pairs),
                    "hard_light_repeat": int(cfg.data.hard_light_repeat)})
        if pair_scale != 1.0:
            doc["pair_scale"] = float(pair_scale)
    return doc


# the student's own photometry (augment.student_view), drawn when a bank is read: a bank's entries do not depend on it
STUDENT_ONLY = ("student_gain", "student_noise", "student_gamma")


def crop_augment(augment: dict) -> dict:
    """The augmentation settings a bank's entries depend on: ``augment`` (a manifest's or ``asdict`` of an
    AugmentConfig, JSON types) without the student-only ones."""
    return {k: v for k, v in json.loads(json.dumps(augment)).items() if k not in STUDENT_ONLY}


def read_manifest(root: str | Path) -> dict:
    """``bank.json`` of a bank folder; ValueError naming the file if it is missing or not a bank's."""
    path = Path(root) / "bank.json"
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no teacher bank here (build one with `astrofeat distill-bank`)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if doc.get("version") != BANK_VERSION:
        raise ValueError(f"{path}: bank version {doc.get('version')!r}, this astrofeat reads {BANK_VERSION}")
    return doc


def _write_manifest(root: Path, doc: dict) -> None:
    tmp = root / ".bank.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True))
    os.replace(tmp, root / "bank.json")


def _resize(out: Path, shapes: dict, old_size: int, doc: dict) -> None:
    """Resize a bank to ``doc['size']`` entries keeping its first ``min(old_size, size)``: enlarge it, or
    cut it to a prefix of built entries. The resized arrays are written beside the old ones
    (``*.npy.grow``), then the manifest names the new size, then they replace the old files
    (:func:`_finish_growth`), so a kill at any point leaves a bank that resumes."""
    keep = min(old_size, int(doc["size"]))
    for k, (dt, shape) in shapes.items():
        src = np.load(out / f"{k}.npy", mmap_mode="r", allow_pickle=False)
        if src.shape[0] != old_size or src.shape[1:] != shape[1:]:
            raise ValueError(f"{out / (k + '.npy')}: shape {src.shape} does not match bank.json; choose another --out")
        dst = np.lib.format.open_memmap(out / f"{k}.npy.grow", mode="w+", dtype=dt, shape=shape)
        dst[:keep] = src[:keep]
        dst.flush()
        del dst, src
    _write_manifest(out, doc)


def _finish_growth(out: Path, shapes: dict) -> None:
    for k in shapes:
        if (out / f"{k}.npy.grow").is_file():
            os.replace(out / f"{k}.npy.grow", out / f"{k}.npy")


def build_bank(cfg, out: str | Path, size: int, batch: int = 8, progress: bool = True, pairs: bool = False,
               pair_scale: float = 1.0) -> dict:
    """Run ``cfg``'s teacher on samples ``0 .. size-1`` of its training stream (``pairs``: image 1 of its
    pair stream, module docstring; ``pair_scale > 1``: image 2 of each pair also scaled by a factor log-uniform in
    ``[1/pair_scale, pair_scale]``, where sec. III-C's pipeline brings the pair to one scale) and store their cell targets in ``out``; resumes a partial bank of the same settings, grows a smaller one (its
    entries are kept: sample ``n`` is the same crop whatever the size) and cuts a larger one whose
    first ``size`` entries are built (a stopped long build then serves as a smaller bank at once).
    Returns the manifest."""
    from astrofeat.data.torch_datasets import PairTrainingSet, SingleImageSet
    from astrofeat.losses.distill import pick_at_peaks, teacher_cell_targets
    from astrofeat.models.registry import load, weights_fingerprint
    from astrofeat.stop import StopFlag

    if cfg.loss.name != "distill" or not cfg.distill.teacher:
        raise ValueError("a teacher bank needs a distillation config (loss.name: distill, distill.teacher)")
    lc = cfg.loss.config or {}
    if lc.get("detection_target") != "cell" or lc.get("descriptor_target") != "peak":
        raise ValueError("a teacher bank stores cell targets: the config needs loss.config.detection_target: cell "
                         "and loss.config.descriptor_target: peak")
    if size < 1 or cfg.data.crop % CELL:
        raise ValueError(f"distill-bank: size must be >= 1 and data.crop a multiple of {CELL} "
                         f"(got size {size}, crop {cfg.data.crop})")
    if not cfg.data.datasets:
        raise ValueError("distill-bank: the config must name its training data sets (data.datasets)")
    if pair_scale != 1.0 and not (pairs and math.isfinite(pair_scale) and pair_scale > 1.0):
        raise ValueError(f"distill-bank: --pair-scale scales image 2 of a pair bank: it needs --pairs and a finite "
                         f"factor > 1 (got {pair_scale})")
    out = Path(out)
    teacher = load(cfg.distill.teacher).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    dim = int(teacher.descriptor_dim)
    roots = list(cfg.data.datasets)
    doc = _manifest(cfg, roots, weights_fingerprint(teacher), size, dim, pairs, pair_scale)
    shapes = _arrays(size, cfg.data.crop, dim, pairs)
    if (out / "bank.json").is_file():
        old = read_manifest(out)
        done = int(old.get("done", 0))
        same = json.loads(json.dumps({**doc, "size": None, "augment": crop_augment(doc["augment"])}))
        if {k: v for k, v in old.items() if k != "done"} | {"size": None, "augment": crop_augment(old.get("augment", {}))} != same:
            raise ValueError(f"{out / 'bank.json'}: a bank of other settings (teacher, crop, data, "
                             f"augmentation, --pairs or --pair-scale differ); choose another --out")
        if int(old["size"]) > size and done < size:
            raise ValueError(f"{out / 'bank.json'}: holds {old['size']} entries ({done} built), more than "
                             f"--size {size}; a bank only grows, or is cut to entries already built "
                             f"(sample n is the same crop whatever the size)")
        if int(old["size"]) != size:  # grow, or cut to the first `size` built entries
            done = min(done, size)
            _resize(out, shapes, int(old["size"]), {**doc, "done": done})
        _finish_growth(out, shapes)
        arrays = {}
        for k, (dt, shape) in shapes.items():
            arrays[k] = np.load(out / f"{k}.npy", mmap_mode="r+", allow_pickle=False)
            if arrays[k].dtype != dt or arrays[k].shape != shape:
                raise ValueError(f"{out / (k + '.npy')}: {arrays[k].dtype} {arrays[k].shape}, expected "
                                 f"{np.dtype(dt)} {shape}; choose another --out")
    else:
        out.mkdir(parents=True, exist_ok=True)
        done = 0
        arrays = {k: np.lib.format.open_memmap(out / f"{k}.npy", mode="w+", dtype=dt, shape=shape)
                  for k, (dt, shape) in shapes.items()}
        _write_manifest(out, {**doc, "done": 0})
    if pairs:
        data = PairTrainingSet(roots, "train", cfg.data.augment, cfg.data.crop, cfg.train.seed,
                               cfg.data.homography_pairs, cfg.data.hard_light_repeat, pair_scale)
    else:
        data = SingleImageSet(roots, "train", cfg.data.augment, cfg.data.crop, cfg.train.seed, train=True)
    if cfg.runtime.threads:
        torch.set_num_threads(int(cfg.runtime.threads))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=size, initial=done, desc=f"teacher bank {out.name}", unit="crop")
    with StopFlag() as stop, torch.no_grad():
        while done < size and not stop:
            end = min(done + batch, size)
            samples = [data[n] for n in range(done, end)]
            x = torch.stack([smp["image1" if pairs else "teacher"] for smp in samples])
            targets = teacher_cell_targets(teacher(x), CELL)
            if pairs:
                arrays["image2"][done:end] = torch.stack([smp["image2"] for smp in samples]).numpy().astype(np.float16)
                aflow = torch.stack([smp["aflow"] for smp in samples]).permute(0, 3, 1, 2)  # (B, 2, c, c): x, y
                arrays["cell_flow"][done:end] = pick_at_peaks(aflow, targets["cell_index"], CELL).numpy()
            arrays["image"][done:end] = x.numpy().astype(np.float16)
            arrays["cell_max"][done:end] = targets["cell_max"].numpy()
            arrays["cell_index"][done:end] = targets["cell_index"].numpy().astype(np.uint8)
            arrays["cell_des"][done:end] = targets["cell_des"].numpy().astype(np.float16)
            for a in arrays.values():
                a.flush()
            done = end
            _write_manifest(out, {**doc, "done": done})
            if bar is not None:
                bar.update(end - bar.n)
    if bar is not None:
        bar.close()
    return {**doc, "done": done}


def open_bank(root: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """``(manifest, arrays)`` of a complete bank, the arrays memory-mapped read-only; ValueError naming
    the file if the bank is unfinished or an array is unreadable or of another dtype or shape."""
    root = Path(root)
    manifest = read_manifest(root)
    size, done = int(manifest["size"]), int(manifest.get("done", 0))
    if done < size:
        raise ValueError(f"{root / 'bank.json'}: {done} of {size} entries built; run "
                         f"`astrofeat distill-bank` again with the same settings to finish it")
    arrays = {}
    shapes = _arrays(size, int(manifest["crop"]), int(manifest["descriptor_dim"]), bool(manifest.get("pairs")))
    for k, (dt, shape) in shapes.items():
        path = root / f"{k}.npy"
        try:
            a = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: unreadable bank array ({e})") from None
        if a.dtype != dt or a.shape != shape:
            raise ValueError(f"{path}: {a.dtype} {a.shape}, expected {np.dtype(dt)} {shape}")
        arrays[k] = a
    return manifest, arrays


def bank_crops(images, n: int, rng: np.random.Generator) -> torch.Tensor:
    """(n, 1, c, c) float32: ``n`` distinct crops of the bank's ``image`` array drawn by ``rng`` (in index order)."""
    if n < 1:
        raise ValueError(f"batch must be at least 1 crop, got {n}")
    idx = np.sort(rng.choice(len(images), size=min(n, len(images)), replace=False))
    return torch.from_numpy(np.asarray(images[idx], np.float32))


class TeacherBankSet(Dataset):
    """Training samples from a complete teacher bank: ``set[m]`` for any sample number ``m >= 0`` returns
    ``dict(teacher (1, c, c), student (1, c, c) float32, cell_max (1, h, w) float32, cell_index (1, h, w)
    int64, cell_des (D, h, w) float32, index)``; entry ``m mod N`` in a fresh order each pass, the
    student's gain and noise drawn from ``(seed, m)``. A pair bank adds ``student2 (1, c, c)`` (image 2 with
    its own gain and noise) and ``cell_flow (2, h, w)``."""

    def __init__(self, root: str | Path, augment, seed: int = 0):
        from astrofeat.data.torch_datasets import _Stream

        self.root = Path(root)
        self.manifest, self.arrays = open_bank(self.root)
        self.cfg = augment.check()
        self.seed = int(seed)
        self._stream = _Stream(int(self.manifest["size"]), self.seed)

    def __len__(self) -> int:
        return int(self.manifest["size"])

    def __getitem__(self, m: int) -> dict[str, torch.Tensor]:
        from astrofeat.data.augment import student_view

        k = self._stream(int(m))
        image = np.asarray(self.arrays["image"][k, 0], np.float32)
        student = student_view(image, np.random.default_rng((self.seed, 2, int(m))), self.cfg)
        item = {"teacher": torch.from_numpy(image)[None], "student": torch.from_numpy(student)[None],
                "cell_max": torch.from_numpy(np.array(self.arrays["cell_max"][k])),
                "cell_index": torch.from_numpy(self.arrays["cell_index"][k].astype(np.int64)),
                "cell_des": torch.from_numpy(self.arrays["cell_des"][k].astype(np.float32)),
                "index": torch.tensor(int(m))}
        if "image2" in self.arrays:
            image2 = np.asarray(self.arrays["image2"][k, 0], np.float32)
            student2 = student_view(image2, np.random.default_rng((self.seed, 3, int(m))), self.cfg)
            item.update({"student2": torch.from_numpy(student2)[None],
                         "cell_flow": torch.from_numpy(np.array(self.arrays["cell_flow"][k]))})
        return item
