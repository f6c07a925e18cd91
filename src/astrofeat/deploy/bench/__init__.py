"""``astrofeat bench``: per-image time split and peak memory of feature extraction (sec. V-C).

Like the paper's on-board measurement (LAFE through ONNX Runtime: load 6.4 %, resize 2.3 %,
inference 84.1 %, sparse extraction 6.1 %, save 0.4 %; memory below 400 MB), each image's time is
split into

- ``load``: read and decode the image file (the generated tiles: 8-bit PGM, uncompressed as a camera
  frame, or PNG with ``--frame-format png``);
- ``resize``: to float32 and to the ``size`` x ``size`` network input (a single scale);
- ``inference``: the dense maps (network forward; for the classical baselines, OpenCV's detection
  and description, which include their own keypoint selection);
- ``sparse``: NMS, top-N and descriptor sampling outside the graph (:mod:`astrofeat.extract.detect`);
- ``save``: writing the image's group to an hloc feature file and flushing it.

Every (method, threads) measurement runs in a fresh subprocess, so peak resident memory (``VmHWM``,
``ru_maxrss``) belongs to that method alone and one method's caches or thread pools never slow
another; initialisation and one warm-up image are not timed. Methods run round-robin, ``repeats``
times, so a shared machine's changing load affects all of them alike; the tables give medians over
all timed images. Methods (``--methods``):

- ``NAME:torch`` / ``NAME:onnx`` / ``NAME:int8``: network ``NAME`` (shipped name or checkpoint
  folder) through torch, ONNX Runtime fp32, or ONNX Runtime int8 (calibrated on the bench images);
  without shipped weights a randomly initialised network is timed (weights do not change the cost,
  and the table says so);
- ``FILE.onnx``: an exported file as it is; ``rootsift``, ``sift``, ``orb``, ``akaze``: OpenCV;
- ``xfeat``, ``disk-orig``: the pretrained peers (the ``peers`` extra);
- any of them with ``+lightglue``: the learned matcher for its descriptors (LightGlue for DISK's 128-D,
  LighterGlue for XFeat's 64-D) timed per pair of consecutive images, beside the extraction time.

Every method gets the same feature budget N = round(0.001 * size^2) and, for networks, detection
threshold ``threshold`` (default 0, so that every method returns the full budget whatever its weights).

Modules: ``plan`` (the settings, the inputs and each method resolved to a file a worker can load),
``worker`` (one measurement in a fresh process: ``python -m astrofeat.deploy.bench --worker JOB``),
``report`` (medians, images per second, issue 18's and sec. V-C's checks, ``bench.md``), ``run`` (:func:`run_bench`).
"""
from __future__ import annotations

from astrofeat.deploy.bench.plan import STAGES, BenchConfig
from astrofeat.deploy.bench.report import BenchResult, acceptance_checks, to_markdown
from astrofeat.deploy.bench.run import run_bench

__all__ = ["STAGES", "BenchConfig", "BenchResult", "acceptance_checks", "run_bench", "to_markdown"]
