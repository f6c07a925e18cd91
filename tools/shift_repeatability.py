"""Repeatability (+-2 px) and mutual-match precision under a pure whole-pixel translation of the Moon crops (grid phase).

    python tools/shift_repeatability.py EVAL_OUT/datasets/hpatches-moon lafe hafe-disk CKPT
"""
import sys, numpy as np, astrofeat
from astrofeat.dataset.format import PairDataset
ds = PairDataset(sys.argv[1])  # an evaluate run's converted Moon set: OUT/datasets/hpatches-moon
ids = sorted({p.image1 for p in ds.pairs})
for m in sys.argv[2:]:
    ex = astrofeat.extractor(m, pyramid=False, threads=2)
    out = []
    for dx, dy in ((0, 0), (8, 8), (1, 0), (2, 2), (4, 4), (3, 5)):
        reps, prec = [], []
        for i in ids:
            x = ds.image(i).astype(np.float32)
            a, b = x[16:16 + 320, 16:16 + 320], x[16 + dy:16 + dy + 320, 16 + dx:16 + dx + 320]
            f1, f2 = ex.extract(a), ex.extract(b)
            k2 = f2.keypoints + [dx, dy]
            d = np.sqrt(((f1.keypoints[:, None] - k2[None]) ** 2).sum(-1))
            reps.append((d.min(1) <= 2).mean())
            mt = astrofeat.match(f1, f2)
            prec.append((np.linalg.norm(f1.keypoints[mt[:, 0]] - k2[mt[:, 1]], axis=1) <= 2).mean())
        out.append(f"({dx},{dy}) {100*np.mean(reps):.0f}/{100*np.mean(prec):.0f}")
    print(f"{m[-22:]:22s} rep/prec: " + "  ".join(out), flush=True)
