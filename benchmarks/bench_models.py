"""Parameters, MACs and CPU forward time at 512^2 of every network (fp32, one image, no grad).

Forward time is the median of ``--runs`` timed passes after one warm-up, with torch using 2 and 1
intra-op threads. On a shared machine the wall time includes waiting for the CPU, so the table also
gives the process CPU time per forward (with 1 thread: the time on a free core) and the load average.
The descriptor-map shape column shows that LAFE's descriptors stay at stride 8 (never upsampled).

    .venv/bin/python benchmarks/bench_models.py              # writes results/models.md + the table in docs/models.md
    .venv/bin/python benchmarks/bench_models.py --models lafe lafe-sm --runs 1 --out -
"""
from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import re
import statistics
import sys
import time
from pathlib import Path

import torch

from astrofeat.models.profile import count_macs, count_parameters
from astrofeat.models.registry import build

ROOT = Path(__file__).resolve().parents[1]
MODELS = ["hafe-r2d2", "hafe-disk", "r2d2-vgg", "r2d2-orig", "lafe", "lafe-sm", "lafe-en0"]
TABLE_START, TABLE_END = "<!-- bench_models:start -->", "<!-- bench_models:end -->"


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def time_forward(model: torch.nn.Module, x: torch.Tensor, threads: int, runs: int) -> tuple[float, float]:
    """(median wall s, median process-CPU s) of ``runs`` forwards after one warm-up."""
    torch.set_num_threads(threads)
    walls, cpus = [], []
    with torch.inference_mode():
        model(x)
        for _ in range(runs):
            w0, c0 = time.perf_counter(), time.process_time()
            model(x)
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def bench(name: str, size: int, runs: int) -> dict:
    torch.manual_seed(0)
    model = build(name).eval()
    x = torch.rand(1, 1, size, size)
    with torch.inference_mode():
        out = model(x)
    row = {"name": name, "params": count_parameters(model), "gmacs": count_macs(model, size, size) / 1e9,
           "des": "x".join(str(d) for d in out["des"].shape[1:]), "stride": model.stride}
    for threads in (2, 1):
        row[f"wall{threads}"], row[f"cpu{threads}"] = time_forward(model, x, threads, runs)
    print(f"{name}: {row}", file=sys.stderr, flush=True)
    return row


def table(rows: list[dict], size: int) -> str:
    lines = [f"| network | parameters | GMACs at {size}^2 | des map (D x h x w) | forward s, 2 threads "
             f"| forward s, 1 thread | CPU s per forward, 2 threads | CPU s per forward, 1 thread |",
             "|---|---:|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['name']} | {r['params']:,} | {r['gmacs']:.2f} | {r['des']} | {r['wall2']:.3f} "
                     f"| {r['wall1']:.3f} | {r['cpu2']:.3f} | {r['cpu1']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=MODELS)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--runs", type=int, default=3, help="timed forwards per thread count (median)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "models.md"),
                    help="markdown file to write, or '-' for stdout only")
    ap.add_argument("--docs", default=str(ROOT / "docs" / "models.md"),
                    help=f"doc whose table between {TABLE_START} and {TABLE_END} is replaced ('' = none)")
    args = ap.parse_args(argv)

    load0 = os.getloadavg()[0]
    started = dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    rows = [bench(n, args.size, args.runs) for n in args.models]
    load1 = os.getloadavg()[0]
    command = "benchmarks/bench_models.py" + ("" if args.models == MODELS else " --models " + " ".join(args.models)) \
        + ("" if args.runs == 3 else f" --runs {args.runs}") + ("" if args.size == 512 else f" --size {args.size}")
    header = (f"`{command}` on {cpu_name()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {started}; "
              f"fp32, batch 1, {args.size}^2, median of {args.runs} runs after a warm-up; load average "
              f"{load0:.1f} at start, {load1:.1f} at end (the machine is shared: wall times include waiting "
              f"for a core, the CPU column does not).")
    body = f"{header}\n\n{table(rows, args.size)}\n"
    print(body)
    if args.out != "-":
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text("# Network size and CPU forward time\n\n" + body)
        if args.docs:
            doc = Path(args.docs)
            text = doc.read_text()
            if TABLE_START not in text or TABLE_END not in text:
                raise SystemExit(f"{doc}: markers {TABLE_START} / {TABLE_END} not found")
            pattern = re.compile(re.escape(TABLE_START) + ".*?" + re.escape(TABLE_END), re.S)
            doc.write_text(pattern.sub(lambda m: f"{TABLE_START}\n{body}{TABLE_END}", text))


if __name__ == "__main__":
    main()
