"""What ``astrofeat bench`` reports: per-method medians (:func:`_summarise`), the acceptance checks
against the paper's on-board figures (sec. V-C) and ``bench.md`` (:func:`to_markdown`)."""
from __future__ import annotations

import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from astrofeat.deploy.bench.plan import STAGES, Method

PAPER_SPLIT = {"load": 6.4, "resize": 2.3, "inference": 84.1, "sparse": 6.1, "save": 0.4}  # sec. V-C, %
MEMORY_LIMIT_MB = 250.0  # issue 18 (the paper's LAFE process stayed below 400 MB)
SPEEDUP_TARGET = 20.0  # LAFE vs HAFE-R2D2 (the paper measured 40x on the Cortex-A53)
ROOTSIFT_RATIO = 0.5  # issue 18: LAFE (ONNX Runtime, 1 thread) at most half RootSIFT's time per image
SPARSE_LIMIT_S = 0.003  # issue 18: the sparse stage of LAFE (ONNX Runtime, 1 thread) below 3 ms


@dataclass
class BenchResult:
    rows: list[dict]
    checks: list[dict]
    machine: dict
    settings: dict
    markdown: str = ""
    paths: dict = field(default_factory=dict)


def _summarise(method: Method, threads: int, runs: list[dict]) -> dict:
    times = np.array([r for run in runs for r in run["times"]], np.float64)  # (images, 5) wall seconds
    cpu = np.array([r for run in runs for r in run["cpu_times"]], np.float64)  # (images, 5) process CPU seconds
    per_run = [float(np.median(np.sum(run["times"], axis=1))) for run in runs]
    matches = [m for run in runs for m in run.get("match_times", [])]
    return {"method": method.label, "family": method.family, "kind": method.kind, "precision": method.precision,
            "weights": method.weights, "threads": threads, "images_timed": int(len(times)), "runs": len(runs),
            "total_s": float(np.median(times.sum(axis=1))), "total_s_per_run": per_run,
            "images_per_s": 1.0 / float(np.median(times.sum(axis=1))),
            "matcher": method.matcher, "match_s": float(np.median(matches)) if matches else None,
            "pairs_timed": len(matches),
            "stages_s": {s: float(np.median(times[:, i])) for i, s in enumerate(STAGES)},
            "stages_pct": {s: 100.0 * float(times[:, i].sum() / times.sum()) for i, s in enumerate(STAGES)},
            "cpu_total_s": float(np.median(cpu.sum(axis=1))),
            "cpu_stages_s": {s: float(np.median(cpu[:, i])) for i, s in enumerate(STAGES)},
            "features": float(np.median([c for run in runs for c in run["features"]])),
            "budget": runs[0]["budget"],
            "peak_rss_mb": float(max(r["peak_rss_mb"] for r in runs)),
            "ru_maxrss_mb": float(max(r["ru_maxrss_mb"] for r in runs)),
            "rss_after_init_mb": float(np.median([r["rss_after_init_mb"] for r in runs])),
            "init_s": float(np.median([r["init_s"] for r in runs])),
            "torch_imported": any(r["torch_imported"] for r in runs),
            "loadavg": [float(min(r["loadavg_start"] for r in runs)), float(max(r["loadavg_end"] for r in runs))]}


def _find(rows: list[dict], threads: int, family: str, kind: str | None = None, precision: str = "fp32"):
    for r in rows:
        if r["threads"] == threads and r["family"] == family and (kind is None or r["kind"] == kind) \
                and r["precision"] == precision:
            return r
    return None


def _ratios(a: dict, b: dict) -> dict:
    """a's cost over b's: pooled medians (wall), the median over runs of each run's ratio (the two
    measured minutes apart, so a shared machine's load changes cancel) and process CPU time."""
    paired = [x / y for x, y in zip(a["total_s_per_run"], b["total_s_per_run"]) if y > 0]
    return {"pooled": a["total_s"] / b["total_s"], "paired": float(np.median(paired)) if paired else float("nan"),
            "cpu": a["cpu_total_s"] / b["cpu_total_s"]}


def _time_check(text: str, a: dict, b: dict, target: float, at_most: bool = True) -> dict:
    """a's time over b's against ``target`` (at most, or at least for a speed-up of b over a)."""
    r = _ratios(a, b)
    ok = (r["paired"] <= target and r["cpu"] <= target) if at_most else (r["paired"] >= target and r["cpu"] >= target)
    return {"check": text, "value": f"{1000 * a['total_s']:.1f} vs {1000 * b['total_s']:.1f} ms wall, "
                                    f"{1000 * a['cpu_total_s']:.1f} vs {1000 * b['cpu_total_s']:.1f} ms CPU; ratio "
                                    f"{r['paired']:.2f} paired, {r['cpu']:.2f} CPU ({r['pooled']:.2f} pooled)",
            "passed": bool(ok), "ratios": r}


def acceptance_checks(rows: list[dict]) -> list[dict]:
    """Issue 18's checks (and sec. V-C's), from rows of one run:

    - LAFE through ONNX Runtime on 1 thread, the faster of fp32 and int8, at most 0.5x RootSIFT's time
      per image on 1 thread (same budget N);
    - its sparse stage (NMS, top-N, descriptor sampling) below 3 ms per image;
    - with the most threads measured, LAFE ONNX and RootSIFT faster than with 1 thread;
    - LAFE (torch, and ONNX Runtime) at least 20x faster than HAFE-R2D2 (torch), 1 thread;
    - every LAFE ONNX Runtime process below 250 MB peak resident memory (torch processes are in the
      table, not checked: torch alone is ~300 MB).

    Time checks pass when both the median of the per-run wall-time ratios (the two methods measured
    minutes apart, so a shared machine's load changes cancel) and the process-CPU-time ratio meet the
    target (for more than one thread, wall time alone: CPU time adds the threads up). The pooled ratio
    is shown too.
    """
    checks = []
    sift = _find(rows, 1, "rootsift", "baseline")
    lafes = [r for r in (_find(rows, 1, "lafe", "onnx", p) for p in ("fp32", "int8")) if r]
    best = min(lafes, key=lambda r: r["total_s"]) if lafes else None
    if best and sift:
        checks.append(_time_check(f"LAFE ONNX {best['precision']} (1 thread; the faster of "
                                  f"{' and '.join(r['precision'] for r in lafes)}) at most {ROOTSIFT_RATIO}x RootSIFT "
                                  f"(1 thread), same budget N = {sift['budget']}", best, sift, ROOTSIFT_RATIO))
    if best:
        sp = best["stages_s"]["sparse"]
        checks.append({"check": f"sparse stage of LAFE ONNX {best['precision']} (1 thread) below "
                                f"{1000 * SPARSE_LIMIT_S:.0f} ms", "value": f"{1000 * sp:.2f} ms",
                       "passed": sp < SPARSE_LIMIT_S})
    most = max((r["threads"] for r in rows), default=1)
    if most > 1:
        for family, kind, prec, label in (("lafe", "onnx", "fp32", "LAFE ONNX fp32"),
                                          ("lafe", "onnx", "int8", "LAFE ONNX int8"),
                                          ("rootsift", "baseline", "fp32", "RootSIFT")):
            one, many = _find(rows, 1, family, kind, prec), _find(rows, most, family, kind, prec)
            if one and many:
                r = _ratios(many, one)
                checks.append({"check": f"{label}: {most} threads faster than 1",
                               "value": f"{1000 * many['total_s']:.1f} vs {1000 * one['total_s']:.1f} ms wall; "
                                        f"ratio {r['paired']:.2f} paired ({r['pooled']:.2f} pooled)",
                               "passed": r["paired"] < 1.0 and r["pooled"] < 1.0, "ratios": r})
    hafe = _find(rows, 1, "hafe-r2d2", "torch")
    for kind in ("torch", "onnx"):
        lafe = _find(rows, 1, "lafe", kind)
        if lafe and hafe:
            checks.append(_time_check(f"LAFE ({'ONNX Runtime' if kind == 'onnx' else 'torch'}) at least "
                                      f"{SPEEDUP_TARGET:.0f}x faster than HAFE-R2D2 (torch), 1 thread",
                                      hafe, lafe, SPEEDUP_TARGET, at_most=False))
    for r in rows:  # the deployed path, as in the paper: LAFE through ONNX Runtime
        if r["family"] == "lafe" and r["kind"] == "onnx":
            checks.append({"check": f"peak resident memory of the {r['method']} process ({r['threads']} "
                                    f"thread{'s' if r['threads'] > 1 else ''}) below {MEMORY_LIMIT_MB:.0f} MB",
                           "value": f"{r['peak_rss_mb']:.0f} MB", "passed": r["peak_rss_mb"] < MEMORY_LIMIT_MB})
    return checks


def machine_info() -> dict:
    import cv2
    import onnxruntime

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "onnxruntime": onnxruntime.__version__, "opencv": cv2.__version__, "platform": platform.platform()}
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        pass
    return info


def to_markdown(res: BenchResult) -> str:
    s, m = res.settings, res.machine
    lines = [f"## Feature extraction at {s['size']}x{s['size']}, single scale",
             "",
             f"Machine: {m['cpu']}, {m['cores']} cores; 1-minute load average {m['loadavg_before'][0]:.1f} before, "
             f"{m['loadavg_after'][0]:.1f} after"
             + (" (above the core count, other jobs competed for the CPU)"
                if max(m["loadavg_before"][0], m["loadavg_after"][0]) > m["cores"] else "")
             + f". ONNX Runtime {m['onnxruntime']}, OpenCV {m['opencv']}"
             + (f", torch {m['torch']}" if "torch" in m else "") + ".",
             f"{len(s['images'])} images ("
             + (f"Moon-texture tiles {s['source_size']}^2, {s['frame_format'].upper()}"
                if s["image_source"] is None
                else f"from {s['image_source']}")
             + f" on disk, the first a warm-up), {s['repeats']} round-robin runs per method in fresh processes "
             f"(at most {s['time_limit_s']:.0f} s of timed work each); medians over all timed images; "
             f"budget N = round({s['density']} h w); detection threshold "
             f"{s['threshold']}; graphs of NAME:onnx / NAME:int8 methods from the {s['exporter']} exporter.",
             "",
             "Wall time per image (ms, median), images per second (1 / wall) and the stages; CPU = process CPU "
             "time per image (ms, median; with 1 thread it leaves out time spent waiting for a core on a shared "
             "machine); match = the method's learned matcher (LightGlue for DISK, LighterGlue for XFeat) per pair "
             "of consecutive bench images, beside the extraction time; each run's median wall time; peak resident "
             "memory of the process.",
             "",
             "| method | threads | wall | images/s | load | resize | inference | sparse | save | CPU | match (ms/pair) "
             "| runs' wall | features | peak RSS (MB) | weights |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---|"]
    for r in res.rows:
        st = r["stages_s"]
        match = f"{1000 * r['match_s']:.1f}" if r.get("match_s") is not None else ""
        lines.append(f"| {r['method']} | {r['threads']} | **{1000 * r['total_s']:.1f}** | {r['images_per_s']:.1f} | "
                     + " | ".join(f"{1000 * st[k]:.1f}" for k in STAGES)
                     + f" | {1000 * r['cpu_total_s']:.1f} | {match} | "
                     + ", ".join(f"{1000 * v:.0f}" for v in r["total_s_per_run"])
                     + f" | {r['features']:.0f} | {r['peak_rss_mb']:.0f} | {r['weights']} |")
    lines += ["", "Share of each stage in the total time (%), and the paper's LAFE on a Cortex-A53 (sec. V-C):", "",
              "| method | threads | " + " | ".join(STAGES) + " |", "|---|---:|" + "---:|" * len(STAGES)]
    for r in res.rows:
        lines.append(f"| {r['method']} | {r['threads']} | "
                     + " | ".join(f"{r['stages_pct'][k]:.1f}" for k in STAGES) + " |")
    lines.append("| paper: LAFE, ONNX Runtime | 1-4 | " + " | ".join(f"{PAPER_SPLIT[k]:.1f}" for k in STAGES) + " |")
    lines += ["", "| check | measured | result |", "|---|---|---|"]
    for c in res.checks:
        lines.append(f"| {c['check']} | {c['value']} | {'PASS' if c['passed'] else 'FAIL'} |")
    no_torch = [r["method"] for r in res.rows if not r["torch_imported"]]
    lines += ["", f"Processes that never imported torch: {', '.join(sorted(set(no_torch))) or 'none'}. "
                  "Peak RSS is the process's VmHWM (the kernel's high-water mark of resident memory).", ""]
    return "\n".join(lines)
