"""Moon set: repeatability (5 px) and the wrong matches whose image-1 keypoint was detected again: detector or descriptor.

    python tools/moon_repeatability.py EVAL_OUT/datasets/hpatches-moon rootsift lafe hafe-disk
"""
import sys
import numpy as np
import astrofeat
from astrofeat.dataset.format import PairDataset
from astrofeat.eval.metrics import ground_truth_positions

ds = PairDataset(sys.argv[1])  # an evaluate run's converted Moon set: OUT/datasets/hpatches-moon
methods = sys.argv[2:] or ["rootsift", "lafe", "hafe-disk"]
for m in methods:
    ex = astrofeat.extractor(m, pyramid=False, threads=2)
    cache = {}
    def feat(i):
        if i not in cache:
            cache[i] = ex.extract(ds.image(i))
        return cache[i]
    tot = dict(poss=0, rep=0, judged=0, correct=0, wrong_rep=0)
    for p in ds.pairs:
        f1, f2 = feat(p.image1), feat(p.image2)
        flow = ds.flow(p)
        rec2 = ds.images[p.image2]
        gt = ground_truth_positions(f1.keypoints.astype(np.float64), flow, (rec2.width, rec2.height))
        ok = np.isfinite(gt[:, 0])
        d = np.linalg.norm(gt[:, None, :] - f2.keypoints[None].astype(np.float64), axis=2)
        dm = np.nan_to_num(d, nan=1e9).min(axis=1); rep = ok & (dm <= 5); tot.setdefault("r2",0); tot.setdefault("r10",0); tot["r2"] += (ok & (dm<=2)).sum(); tot["r10"] += (ok & (dm<=10)).sum()
        mt = astrofeat.match(f1, f2)
        j = mt[ok[mt[:, 0]]]
        err = np.linalg.norm(f2.keypoints[j[:, 1]] - gt[j[:, 0]], axis=1)
        corr = err <= 5
        tot["poss"] += ok.sum(); tot["rep"] += rep.sum(); tot["judged"] += len(j); tot["correct"] += corr.sum()
        tot["wrong_rep"] += (rep[j[:, 0]] & ~corr).sum()
    print(f"{m:12s} rep {100*tot['rep']/tot['poss']:.1f}% of possible; MMA {100*tot['correct']/tot['judged']:.1f}; "
          f"wrong matches {tot['judged']-tot['correct']} of which kp1 repeatable {tot['wrong_rep']}; "
          f"rep2 {100*tot['r2']/tot['poss']:.1f} rep10 {100*tot['r10']/tot['poss']:.1f} matches/possible {tot['judged']/tot['poss']:.2f}", flush=True)
