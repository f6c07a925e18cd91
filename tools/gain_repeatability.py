"""Repeatability (+-2 px) and mutual-match precision of extractors under a pure exposure change of the Moon crops.
    python tools/gain_repeatability.py EVAL_OUT/datasets/hpatches-moon lafe hafe-disk"""
import sys, numpy as np, astrofeat
from astrofeat.dataset.format import PairDataset
ds = PairDataset(sys.argv[1])  # an evaluate run's converted Moon set: OUT/datasets/hpatches-moon
ids = sorted({p.image1 for p in ds.pairs})
for m in sys.argv[2:]:
    ex = astrofeat.extractor(m, pyramid=False, threads=2)
    for g, y in ((1.0, 1.0), (1.5, 1.0), (1 / 1.5, 1.0), (1.0, 1.5), (1.0, 1 / 1.5)):
        reps, precs = [], []
        for i in ids:
            x = ds.image(i).astype(np.float32)
            x2 = np.clip(g * x ** y, 0, 1).astype(np.float32)
            x = x.copy()
            if (g, y) == (1.0, 1.0):
                x2 = np.clip(x + np.random.default_rng(0).normal(0, 0.005, x.shape), 0, 1).astype(np.float32)
            f1, f2 = ex.extract(x), ex.extract(x2)
            d = np.sqrt(((f1.keypoints[:, None] - f2.keypoints[None]) ** 2).sum(-1))
            reps.append((d.min(1) <= 2).mean())
            mt = astrofeat.match(f1, f2)
            precs.append((np.linalg.norm(f1.keypoints[mt[:, 0]] - f2.keypoints[mt[:, 1]], axis=1) <= 2).mean())
        print(f"{m[-30:]:30s} gain {g:.2f} gamma {y:.2f}: rep {100*np.mean(reps):.1f} MNN prec {100*np.mean(precs):.1f}", flush=True)
