"""Training step time of every model on this machine, fp32 and bf16 autocast.

Times :meth:`astrofeat.train.loop.Trainer.train_step` (forward of both images, loss, backward, Adam
step) on batches prefetched from the real data path, so data loading is excluded from the step time
and reported on its own (one batch, augmentation in this process). Paper sizes (sec. V-A): batch 8 x
224^2 for HAFE; LAFE trains at 32 x 448^2 in the paper, here at ``--lafe-batch`` x ``--lafe-crop``
(default 8 x 224^2: the same pixels as a HAFE batch) because the teacher's forward alone makes the
paper size impractical on a laptop-class CPU; the table says which size each row used.

    .venv/bin/python benchmarks/bench_train.py                      # all models, writes results/train.md
    .venv/bin/python benchmarks/bench_train.py --models hafe-r2d2 --steps 2 --out -
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from astrofeat.data.homography_pairs import value_noise, write_homography_pairs
from astrofeat.models.registry import build, save_checkpoint
from astrofeat.train.config import load_train_config
from astrofeat.train.loop import Trainer
from astrofeat.train.runtime import cpu_has_bf16_matmul, hardware_description

MODELS = {"hafe-r2d2": "r2d2", "hafe-disk": "disk", "r2d2-vgg": "r2d2", "lafe": "distill", "lafe-sm": "distill"}


def make_dataset(root: Path, size: int, n: int = 10) -> Path:
    rng = np.random.default_rng(0)
    return write_homography_pairs(root, [value_noise(rng, size, size) for _ in range(n)], val_pairs=2)


def time_model(model: str, data: Path, teacher: str, batch: int, crop: int, bf16: bool, channels_last: bool,
               steps: int, out: Path) -> dict:
    loss = MODELS[model]
    o = [f"model.name={model}", f"loss.name={loss}", f"data.datasets=[{data}]", f"data.crop={crop}",
         "data.workers=0", f"data.augment.min_edge={crop}", f"data.augment.max_edge={crop + 32}",
         f"train.batch={batch}", f"train.steps={steps + 1}", "runtime.progress=false",
         f"runtime.bf16={'on' if bf16 else 'off'}", f"runtime.channels_last={str(channels_last).lower()}"]
    if loss == "distill":
        o.append(f"distill.teacher={teacher}")
    trainer = Trainer(load_train_config(None, o), out)
    loader = iter(trainer._loader())
    t0 = time.perf_counter()
    batches = [next(loader)]
    data_s = time.perf_counter() - t0
    batches += [next(loader) for _ in range(steps)]
    trainer.model.train()
    times, cpu = [], []
    for i, b in enumerate(batches):
        t0, c0 = time.perf_counter(), time.process_time()
        terms = trainer.train_step(b)
        trainer.step += 1
        if i > 0:  # the first step warms up oneDNN kernels and allocators
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        if not np.isfinite(terms["loss"]):
            raise RuntimeError(f"{model}: non-finite loss {terms['loss']}")
    return {"step_s": statistics.median(times), "min_s": min(times), "cpu_s": statistics.median(cpu), "data_s": data_s,
            "params": sum(p.numel() for p in trainer.model.parameters())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--steps", type=int, default=3, help="timed steps per setting (after one warm-up step)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--crop", type=int, default=224)
    ap.add_argument("--lafe-batch", type=int, default=8)
    ap.add_argument("--lafe-crop", type=int, default=224)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--no-channels-last", action="store_true")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "train.md"), help="'-' = stdout only")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    channels_last = not args.no_channels_last
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = make_dataset(tmp / "data", max(args.crop, args.lafe_crop) + 64)
        torch.manual_seed(0)
        teacher = str(save_checkpoint(build("hafe-r2d2"), tmp / "teacher", {"notes": "untrained, benchmark"}))
        for model in args.models:
            lafe = MODELS[model] == "distill"
            batch, crop = (args.lafe_batch, args.lafe_crop) if lafe else (args.batch, args.crop)
            r = {"model": model, "loss": MODELS[model], "batch": batch, "crop": crop}
            for bf16 in (False, True):
                t = time_model(model, data, teacher, batch, crop, bf16, channels_last, args.steps,
                               tmp / f"run-{model}-{int(bf16)}")
                r["bf16" if bf16 else "fp32"] = t
                print(f"{model:10s} {'bf16' if bf16 else 'fp32'} {batch} x {crop}^2: {t['step_s']:.2f} s/step "
                      f"(min {t['min_s']:.2f}, CPU {t['cpu_s']:.2f} s), data {t['data_s']:.2f} s/batch, "
                      f"load average {os.getloadavg()[0]:.1f}", flush=True)
            rows.append(r)
    lines = [
        "# Training step time (CPU)", "",
        f"Command: `.venv/bin/python benchmarks/bench_train.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
        f"Machine: {hardware_description(torch.device('cpu'))}; bf16 matrix units: "
        f"{'yes' if cpu_has_bf16_matmul() else 'no'}; torch {torch.__version__}; Python {platform.python_version()}; "
        f"channels_last {'on' if channels_last else 'off'}; load average at the end {os.getloadavg()[0]:.1f} "
        f"(the machine's other processes compete for its {os.cpu_count()} cores: wall times above the CPU "
        "time divided by the threads mean the step waited for a core).",
        "",
        "One step = forward of both images (HAFE) or teacher + student forward (LAFE), loss, backward, Adam step; "
        f"median of {args.steps} steps after one warm-up step. Data = building one batch in the training "
        "process (read PNG + flow, sec. III-C augmentation); with `data.workers` >= 1 it overlaps the step. "
        "CPU s = process CPU time of the step (all threads).",
        "",
        "| model | loss | batch x crop | params | fp32 s/step | bf16 s/step | bf16 speed-up | fp32 CPU s | bf16 CPU s "
        "| data s/batch |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f, b = r["fp32"], r["bf16"]
        lines.append(f"| {r['model']} | {r['loss']} | {r['batch']} x {r['crop']}² | {f['params'] / 1e6:.2f} M | "
                     f"{f['step_s']:.2f} | {b['step_s']:.2f} | {f['step_s'] / b['step_s']:.2f}x | {f['cpu_s']:.2f} | "
                     f"{b['cpu_s']:.2f} | {f['data_s']:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
