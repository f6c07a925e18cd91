"""One measurement of ``astrofeat bench`` in a fresh process (``python -m astrofeat.deploy.bench --worker
JOB``): the method's extractor from :func:`~astrofeat.extract.methods.make_extractor`, then every image
timed stage by stage (load, resize, inference, sparse, save) and the process's peak memory. Nothing
here imports torch unless the method is a torch network."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from astrofeat.deploy.bench.plan import STAGES


def _proc_status_kb(key: str) -> float:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return float("nan")


def _peak_rss_mb() -> tuple[float, float]:
    """(VmHWM, ru_maxrss) of this process in MiB (ru_maxrss is KiB on Linux, bytes on macOS)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    ru_mb = ru / 1024.0 if sys.platform != "darwin" else ru / 2 ** 20
    return _proc_status_kb("VmHWM") / 1024.0, ru_mb


def _worker_extractor(job: dict):
    from astrofeat.extract.config import DetectConfig
    from astrofeat.extract.methods import make_extractor

    detect = DetectConfig(pyramid=False, detection_threshold=job["threshold"], density=job["density"])
    if job["kind"] in ("torch", "peer"):
        import torch

        torch.set_num_interop_threads(1)  # before the first parallel work of this process
    return make_extractor(job["path"], detect, threads=job["threads"] if job["kind"] != "baseline" else None)


class _Clock:
    """Wall and process-CPU time of each stage of one image, added up by stage."""

    def __init__(self):
        self.wall = dict.fromkeys(STAGES, 0.0)
        self.cpu = dict.fromkeys(STAGES, 0.0)
        self._t, self._c = time.perf_counter(), time.process_time()

    def tick(self, stage: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.wall[stage] += t - self._t
        self.cpu[stage] += c - self._c
        self._t, self._c = t, c

    def move(self, wall: float, cpu: float, src: str, dst: str) -> None:
        """Book time measured inside stage ``src`` to stage ``dst`` (a network run inside the sparse stage)."""
        self.wall[src] -= wall
        self.cpu[src] -= cpu
        self.wall[dst] += wall
        self.cpu[dst] += cpu


def _extract_timed(ex, img: np.ndarray, job: dict, clock: _Clock):
    """Features of one image at a single scale, its time booked to inference and sparse."""
    from astrofeat.extract.detect import Level, feature_budget, sparse_from_levels

    size = job["size"]
    if job["kind"] == "baseline" or not hasattr(ex, "dense_maps"):  # OpenCV, XFeat: their own detection
        feats = ex.extract(img)
        clock.tick("inference")
        return feats
    level = Level(size, size, 1.0, 1.0)
    n = feature_budget(size, size, job["density"])
    if not getattr(ex, "sparse", False):
        maps = ex.dense_maps(img)
        clock.tick("inference")
        feats = sparse_from_levels([maps], [level], ex.stride, n, ex.cfg, (size, size))
        clock.tick("sparse")
        return feats
    maps = ex.detection_maps(img)  # ONNX Runtime; LAFE's descriptors computed at the keypoints only
    clock.tick("inference")
    cell = getattr(ex, "cell_run_seconds", [0.0, 0.0])  # ONNX Runtime's cell graph is network time
    before = tuple(cell)
    feats = sparse_from_levels([maps], [level], ex.stride, n, ex.cfg, (size, size),
                               describe=lambda li, xy: ex.describe(maps, xy))
    clock.tick("sparse")
    clock.move(cell[0] - before[0], cell[1] - before[1], "sparse", "inference")
    return feats


def _time_matches(job: dict, feats: list) -> list[float]:
    """Wall seconds per pair of the method's learned matcher on consecutive images (first pair a warm-up)."""
    from astrofeat.extract.lightglue import lightglue_for

    matcher = lightglue_for(feats[0])
    out = []
    for i in range(len(feats) - 1):
        t = time.perf_counter()
        matcher(feats[i], feats[i + 1])
        if i:
            out.append(time.perf_counter() - t)
    return out


def run_worker(job: dict) -> dict:
    """Time one method on the job's images in this process (see the module docstring)."""
    import cv2

    cv2.setNumThreads(job["threads"])  # OpenCV's resize and SIFT use their own pool
    from astrofeat.extract.detect import feature_budget, resize_image
    from astrofeat.extract.feature_file import FeatureFile
    from astrofeat.features import as_float_image
    from astrofeat.io import read_image

    load0 = os.getloadavg()[0]
    t_init = time.perf_counter()
    ex = _worker_extractor(job)
    size = job["size"]
    rss_init = _peak_rss_mb()[0]
    init_s = time.perf_counter() - t_init
    rows, cpu_rows, counts, kept = [], [], [], []
    spent = 0.0
    with FeatureFile(job["features"], ex.config(), overwrite=True) as ff:
        for i, path in enumerate(job["images"]):
            clock = _Clock()
            raw = read_image(path)
            clock.tick("load")
            img = resize_image(as_float_image(raw), size, size)
            clock.tick("resize")
            feats = _extract_timed(ex, img, job, clock)
            ff.write(Path(path).name, feats)
            clock.tick("save")
            if job.get("matcher"):
                kept.append(feats)
            if i == 0:  # warm-up: first-run allocations, lazy initialisation
                continue
            rows.append([clock.wall[s] for s in STAGES])
            cpu_rows.append([clock.cpu[s] for s in STAGES])
            counts.append(len(feats))
            spent += sum(rows[-1])
            if spent > job["time_limit_s"] and len(rows) >= 2:
                break
    match_times = _time_matches(job, kept) if job.get("matcher") and len(kept) >= 3 else []
    vmhwm, maxrss = _peak_rss_mb()
    return {"times": rows, "cpu_times": cpu_rows, "features": counts, "init_s": init_s, "peak_rss_mb": vmhwm,
            "ru_maxrss_mb": maxrss, "match_times": match_times,
            "rss_after_init_mb": rss_init, "torch_imported": "torch" in sys.modules,
            "loadavg_start": load0, "loadavg_end": os.getloadavg()[0], "budget": feature_budget(size, size,
                                                                                              job["density"])}


def _spawn(job: dict, timeout: float) -> dict:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[var] = str(job["threads"])
    proc = subprocess.run([sys.executable, "-m", "astrofeat.deploy.bench", "--worker", json.dumps(job)],
                          capture_output=True, text=True, env=env, timeout=timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise RuntimeError(f"bench worker for {job['label']} ({job['threads']} threads) failed "
                           f"(exit {proc.returncode}): {' | '.join(tail)}")
    return json.loads(lines[-1])


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print(json.dumps(run_worker(json.loads(sys.argv[2]))))
        return
    raise SystemExit("usage: python -m astrofeat.deploy.bench --worker JOB_JSON (use `astrofeat bench`)")

