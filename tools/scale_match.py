"""How a method's single-scale features survive a change of image scale: each image against itself resized.

Issue 14's held-out same-Sun pairs split in two: where the camera distance changes by ~45 % (9 of 22
pairs) the student scored 7.7 % M-Score against the teacher's 22.8 % and RootSIFT's 37.3 %, and failed
the pose on 6 of them. This isolates the scale change from everything else a rendered pair changes:
image ``I`` and ``resize(I, s)`` (sides rounded to multiples of 8), the same detection budget rule
N = round(0.001 h w) on each, mutual nearest neighbours, and a match correct when the two keypoints
lie within 5 px of each other in ``I``'s pixels (``x_I = (x_s + 0.5) / s - 0.5``).

    python tools/scale_match.py /work/data/heldout/images -m lafe -m hafe-disk -m rootsift --scale 0.75 --scale 0.55

Prints, per scale and method, the share of the resized image's features matched correctly (the
M-Score's numerator over the smaller budget) and the repeatability (share of ``I``'s features with a
feature of the resized image within 5 px).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def scale_scores(extractor, images: list[np.ndarray], scale: float, px: float = 5.0) -> tuple[float, float]:
    """Mean correct-match share and mean repeatability of ``extractor`` over ``images`` at ``scale``."""
    from astrofeat.extract.api import match
    from astrofeat.extract.detect import resize_image

    correct, repeat = [], []
    for a in images:
        h, w = a.shape
        hs, ws = max(8, int(round(h * scale / 8)) * 8), max(8, int(round(w * scale / 8)) * 8)
        b = resize_image(a, ws, hs)
        fa, fb = extractor.extract(a), extractor.extract(b)
        if len(fa) == 0 or len(fb) == 0:
            correct.append(0.0)
            repeat.append(0.0)
            continue
        back = (fb.keypoints + 0.5) * np.array([w / ws, h / hs]) - 0.5  # resized pixels -> I's pixels
        dist = np.linalg.norm(fa.keypoints[:, None] - back[None], axis=2)
        repeat.append(float((dist.min(1) < px).mean()))
        m = match(fa, fb)
        ok = dist[m[:, 0], m[:, 1]] < px if len(m) else np.zeros(0, bool)
        correct.append(float(ok.sum()) / min(len(fa), len(fb)))
    return float(np.mean(correct)), float(np.mean(repeat))


def main() -> None:
    from astrofeat.extract.api import extractor
    from astrofeat.features import as_float_image
    from astrofeat.io import read_image

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("images", help="a folder of images (every *.png, sorted, then --every / --limit)")
    ap.add_argument("-m", "--method", action="append", required=True, help="method name or checkpoint (repeat)")
    ap.add_argument("--scale", action="append", type=float, help="resize factor (repeat; default 0.75 and 0.55)")
    ap.add_argument("--every", type=int, default=2, help="take every k-th image (default 2)")
    ap.add_argument("--limit", type=int, default=12, help="at most this many images (default 12)")
    args = ap.parse_args()
    paths = sorted(Path(args.images).glob("*.png"))[::args.every][:args.limit]
    if not paths:
        raise SystemExit(f"{args.images}: no *.png images")
    images = [as_float_image(read_image(p)) for p in paths]
    print(f"{len(images)} images from {args.images}")
    for s in args.scale or [0.75, 0.55]:
        cells = []
        for name in args.method:
            c, r = scale_scores(extractor(name, pyramid=False), images, s)
            cells.append(f"{Path(name).name} {100 * c:.1f} % (repeatability {100 * r:.0f} %)")
        print(f"scale {s}: " + " | ".join(cells))


if __name__ == "__main__":
    main()
