"""Deployment benchmark (issue 5): ``astrofeat bench`` at 512^2 plus ``astrofeat extract`` on a render.

1. ``astrofeat bench`` (astrofeat.deploy.bench.run_bench): LAFE through torch, ONNX Runtime fp32 and
   int8, HAFE-R2D2 and RootSIFT, 1 thread and all threads, each in fresh processes, round-robin
   repeats; the three acceptance checks (LAFE ONNX 1 thread <= RootSIFT 1 thread, LAFE >= 20x
   faster than HAFE-R2D2, LAFE process below 400 MB).
2. With ``--extract DIR`` (e.g. a render from ``astrofeat render --pairs 100 --size 512 --seed 5
   DIR``): ``astrofeat extract DIR/images`` with the LAFE ONNX file, killed with SIGKILL about half
   way, then re-run to completion; the file is read back with h5py and checked for the hloc layout.

The machine's load is recorded (load averages, the busiest other processes) because a shared
machine's timings depend on it.

    python benchmarks/bench_deploy.py [--out DIR] [--extract /tmp/deploy_render] [--repeats 3]
        [--results benchmarks/results/deploy.md]
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _cpu_ticks() -> dict[int, tuple[int, str, int]]:
    """pid -> (utime + stime clock ticks, command line, resident pages) of every user process."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        if not cmd:  # kernel threads
            continue
        fields = stat[stat.rfind(")") + 2:].split()
        out[int(d.name)] = (int(fields[11]) + int(fields[12]), cmd, int(fields[21]))
    return out


def busiest_processes(n: int = 6, interval: float = 2.0, min_percent: float = 5.0) -> list[str]:
    """The processes (other than this one) that used at least ``min_percent`` of a core over the
    next ``interval`` seconds, busiest first."""
    hz, page = os.sysconf("SC_CLK_TCK"), os.sysconf("SC_PAGE_SIZE")
    a = _cpu_ticks()
    time.sleep(interval)
    b = _cpu_ticks()
    rows = []
    for pid, (ticks, cmd, rss) in b.items():
        if pid == os.getpid() or pid not in a:
            continue
        pct = 100.0 * (ticks - a[pid][0]) / hz / interval
        if pct >= min_percent:
            rows.append((pct, f"{pct:5.0f} % of a core, {rss * page / 2 ** 20:6.0f} MB: {cmd[:100]}"))
    return [r for _, r in sorted(rows, reverse=True)[:n]] or [f"(none above {min_percent:.0f} % of a core)"]


def _count_groups(path: Path) -> tuple[int, list[str]]:
    import h5py

    problems: list[str] = []
    names: list[str] = []
    with h5py.File(path, "r") as h:
        def visit(name, obj):
            if isinstance(obj, h5py.Group) and "keypoints" in obj:
                names.append(name)
                k = obj["keypoints"].shape[0]
                if obj["keypoints"].shape != (k, 2) or obj["descriptors"].shape[1] != k or \
                        obj["scores"].shape != (k,) or obj["scales"].shape != (k,) or obj["image_size"].shape != (2,):
                    problems.append(name)
        h.visititems(visit)
    return len(names), problems


def extract_run(images: Path, model: Path, out: Path) -> list[str]:
    """Kill ``astrofeat extract`` half way with SIGKILL, resume it, verify the file; Markdown lines."""
    total = sum(1 for p in images.rglob("*.png"))
    cmd = [sys.executable, "-c", "from astrofeat.cli import main; main()", "extract", str(images), "--model",
           str(model), "--out", str(out), "--threshold", "0", "--threads", "1"]
    if out.exists():
        out.unlink()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    buf, done = b"", 0
    while proc.poll() is None:
        buf += os.read(proc.stderr.fileno(), 4096)
        done = max((int(c) for c in re.findall(rb"(\d+)/%d " % total, buf)), default=0)
        if done >= total // 2:
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    t_first = time.perf_counter() - t0
    in_file, _ = _count_groups(out)
    t0 = time.perf_counter()
    second = subprocess.run([*cmd, "--no-progress"], capture_output=True, text=True)
    t_second = time.perf_counter() - t0
    final, problems = _count_groups(out)
    summary = second.stdout.strip().splitlines()
    per_image = (t_first + t_second) / max(total, 1)
    return [f"## `astrofeat extract` on {total} rendered 512^2 images, killed half way and resumed", "",
            f"- command: `astrofeat extract {images} --model {model.name} --out {out.name} --threshold 0 --threads 1` "
            "(pyramid on: 4 levels per octave down to 128 px, budget N = round(0.001 h w) = 262)",
            f"- first run: SIGKILL after the progress bar showed {done}/{total}; {t_first:.1f} s wall "
            f"(process start included); the file then held {in_file} complete image groups",
            f"- second run (same command): exit {second.returncode}, {t_second:.1f} s wall; it printed: "
            f"`{summary[0] if summary else ''}`",
            f"- read back with h5py: {final} groups in the hloc layout (keypoints (N, 2), descriptors (D, N), "
            f"scores, scales, image_size), {len(problems)} malformed",
            f"- {per_image:.2f} s per image over both runs, process start-ups included", ""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_deploy"))
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--count", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--exporter", default="dynamo")
    ap.add_argument("--images", default=None, help="bench images (default: Moon-texture tiles)")
    ap.add_argument("--methods", default=None, help="comma-separated, as `astrofeat bench --methods`")
    ap.add_argument("--threads", default="1,all")
    ap.add_argument("--extract", type=Path, default=None, help="a rendered dataset (or image folder) to extract")
    ap.add_argument("--results", type=Path, default=REPO / "benchmarks" / "results" / "deploy.md")
    args = ap.parse_args()

    from astrofeat.deploy.bench import BenchConfig, run_bench

    load_before, procs_before = os.getloadavg(), busiest_processes()
    t0 = time.perf_counter()
    cfg = BenchConfig(size=args.size, count=args.count, repeats=args.repeats, time_limit_s=args.time_limit,
                      exporter=args.exporter, images=args.images, threads=tuple(args.threads.split(",")))
    if args.methods:
        cfg.methods = tuple(args.methods.split(","))
    res = run_bench(cfg, args.out, echo=lambda m: print(m, file=sys.stderr, flush=True))
    bench_s = time.perf_counter() - t0
    procs_after = busiest_processes()
    lines = ["# Deployment benchmark", "",
             f"Produced by `python benchmarks/bench_deploy.py {' '.join(sys.argv[1:])}` "
             f"({time.strftime('%Y-%m-%d %H:%M')}); the bench took {bench_s / 60:.1f} min. Weights: "
             "randomly initialised networks (no shipped weights yet); cost does not depend on the weights.", "",
             "### Load on the machine", "",
             f"Load average (1, 5, 15 min) before: {', '.join(f'{v:.1f}' for v in load_before)}; after: "
             f"{', '.join(f'{v:.1f}' for v in os.getloadavg())}, on {os.cpu_count()} cores. Other processes using "
             "at least 5 % of a core (sampled over 2 s) at the start:", ""]
    lines += [f"    {p}" for p in procs_before] + ["", "and at the end:", ""] + [f"    {p}" for p in procs_after]
    lines += ["", res.markdown]
    if args.extract:
        images = args.extract / "images" if (args.extract / "images").is_dir() else args.extract
        model = next(Path(m["path"]) for m in res.settings["methods"]
                     if m["kind"] == "onnx" and m["precision"] == "fp32")
        lines += extract_run(images, model, args.out / "features.h5")
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nwritten: {args.results}", file=sys.stderr)


if __name__ == "__main__":
    main()
