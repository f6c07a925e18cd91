from __future__ import annotations

import os
from pathlib import Path

import pytest

# keep the 2-core machine responsive when several test processes run
os.environ.setdefault("OMP_NUM_THREADS", "2")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` beside the checkout (developers and CI only; never a user's machine)."""
    if not (SHARED / "data").is_dir():
        pytest.skip(f"{SHARED} is absent: real shapes and mission files exist only beside a developer checkout")
    return SHARED
