"""Training logs: append-only CSV files and TensorBoard scalars."""
from __future__ import annotations

import csv
from pathlib import Path


class CsvLog:
    """Append-only CSV whose columns are fixed by the first row written (resumes keep the header)."""

    def __init__(self, path: Path, truncate_after_step: int | None = None):
        self.path, self.fields = path, None
        if path.is_file():
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                rows = list(reader)
                self.fields = list(reader.fieldnames) if reader.fieldnames else None
            if truncate_after_step is not None and rows:
                # a killed run may have logged steps after its last checkpoint: drop them
                kept = [r for r in rows if int(float(r.get("step", 0) or 0)) <= truncate_after_step]
                self._write_all(kept)

    def _write_all(self, rows: list[dict]) -> None:
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict) -> None:
        new = self.fields is None
        if new:
            self.fields = list(row.keys())
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def summary_writer(path: Path):
    """TensorBoard writer (torch.utils.tensorboard, else tensorboardX); None when neither is installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            return None
    return SummaryWriter(str(path))
