"""Compare methods across `astrofeat evaluate` output directories, pair by pair.

    python tools/compare_eval.py EVAL_DIR [EVAL_DIR ...] [--base disk-orig]

For each subset (same / easy / hard with ``subsets.rule=light3``) and method: the mean M-Score (%), the
pose failures, and against ``--base`` (evaluated on the same pairs in any of the directories) the ratio
of mean M-Scores and the paired per-pair difference, mean +- standard error. A method name that occurs
in several directories is labelled ``DIR:METHOD`` (the base is then the first directory's); the directories must cover the same dataset.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import Counter, defaultdict
from pathlib import Path


def read(dirs: list[Path]) -> dict[str, dict[str, dict]]:
    """``{label: {pair: row}}`` from each directory's pairs.csv."""
    per_dir = {}
    for d in dirs:
        path = d / "pairs.csv"
        if not path.is_file():
            sys.exit(f"{path}: not found (is {d} an `astrofeat evaluate` output directory?)")
        per_dir[d] = defaultdict(dict)
        for r in csv.DictReader(open(path, newline="")):
            per_dir[d][r["method"]][r["pair"]] = r
    counts = Counter(m for methods in per_dir.values() for m in methods)
    names_unique = len({d.name for d in dirs}) == len(dirs)
    out = {}
    for d, methods in per_dir.items():
        for m, rows in methods.items():
            out[m if counts[m] == 1 else f"{d.name if names_unique else d}:{m}"] = rows
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--base", default="disk-orig", help="the method the others are compared with")
    args = ap.parse_args(argv)
    methods = read(args.dirs)
    if args.base not in methods:  # evaluated in several directories: the first one's
        args.base = next((k for k in methods if k.endswith(":" + args.base)), args.base)
    if args.base not in methods:
        sys.exit(f"--base {args.base}: not among the methods {sorted(methods)}")
    base = methods[args.base]
    subsets = sorted({r["subset"] for r in base.values()}, key=lambda s: ("same", "easy", "hard").index(s)
                     if s in ("same", "easy", "hard") else 3)
    for sub in subsets:
        pairs = [p for p, r in base.items() if r["subset"] == sub]
        print(f"--- {sub} ({len(pairs)} pairs)")
        for name, rows in methods.items():
            missing = [p for p in pairs if p not in rows]
            if missing:
                print(f"{name:44s} lacks {len(missing)} of these pairs; skipped")
                continue
            ms = [100 * float(rows[p]["m_score"]) for p in pairs]
            fails = sum(rows[p]["pose_status"] != "ok" for p in pairs)
            line = f"{name:44s} M-Score {sum(ms) / len(ms):6.2f}  fails {fails:3d}"
            if name != args.base:
                b = [100 * float(base[p]["m_score"]) for p in pairs]
                diff = [x - y for x, y in zip(ms, b)]
                mu = sum(diff) / len(diff)
                se = math.sqrt(sum((x - mu) ** 2 for x in diff) / max(len(diff) - 1, 1) / len(diff))
                line += f"  ratio {sum(ms) / max(sum(b), 1e-12):5.3f}  paired diff {mu:+.2f} +- {se:.2f}"
            print(line)


if __name__ == "__main__":
    main()
