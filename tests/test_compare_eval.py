"""tools/compare_eval.py: paired comparison of methods across evaluation directories."""
from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import pytest

FIELDS = ["method", "pair", "subset", "m_score", "pose_status"]


def write(d: Path, rows: list[tuple]) -> Path:
    d.mkdir(parents=True)
    with open(d / "pairs.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(FIELDS)
        w.writerows(rows)
    return d


def tool():
    spec = importlib.util.spec_from_file_location("compare_eval", Path(__file__).parents[1] / "tools" / "compare_eval.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ratio_and_paired_difference(tmp_path, capsys):
    a = write(tmp_path / "a", [("disk-orig", "p1", "hard", 0.02, "failed"), ("disk-orig", "p2", "hard", 0.04, "ok"),
                               ("net", "p1", "hard", 0.03, "ok"), ("net", "p2", "hard", 0.06, "ok")])
    b = write(tmp_path / "b", [("net", "p1", "hard", 0.01, "failed"), ("net", "p2", "hard", 0.02, "failed")])
    tool().main([str(a), str(b)])
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "--- hard (2 pairs)"
    a_net = next(line for line in out if line.startswith("a:net"))
    b_net = next(line for line in out if line.startswith("b:net"))
    assert "M-Score   4.50" in a_net and "fails   0" in a_net and "ratio 1.500" in a_net
    assert "paired diff +1.50 +- 0.50" in a_net  # differences 1 and 2 points
    assert "ratio 0.500" in b_net and "fails   2" in b_net
    with pytest.raises(SystemExit, match="--base rootsift"):
        tool().main([str(a), "--base", "rootsift"])
    with pytest.raises(SystemExit, match="pairs.csv: not found"):
        tool().main([str(tmp_path / "none")])
