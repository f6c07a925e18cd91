"""astrofeat: CNN local features for optical navigation near asteroids and comets.

Knuuttila, Kestilä, Kallio, *CNN-based local features for navigation near an asteroid*, IEEE Access 2023.
"""
from __future__ import annotations

__version__ = "0.1.0"

from astrofeat.features import Extractor, Features  # noqa: E402

__all__ = ["Extractor", "Features", "load", "__version__"]


def load(name_or_path, device: str = "cpu"):
    """A ready model from a shipped name (``"lafe"``, ``"hafe-r2d2"``, ...) or a checkpoint path."""
    from astrofeat.models.registry import load as _load

    return _load(name_or_path, device=device)
