"""Feature files in the hloc layout (DESIGN.md, "Feature files").

One HDF5 file per extractor and dataset; one group per image name with ``keypoints (N, 2)``,
``descriptors (D, N)``, ``scores (N,)``, ``image_size (2,)`` (width, height) and ``scales (N,)``.
File attributes: ``config`` (the extractor's config JSON), ``descriptor_metric``, ``format``.
A file made with another configuration is refused unless ``overwrite=True``, so cached features
from different settings are never mixed.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from astrofeat.features import Features

FORMAT = "astrofeat-features-hloc-1"



def write_group(g, features: Features) -> None:
    """Fill the h5py group ``g`` with one image's features in hloc's layout: keypoints (N, 2),
    descriptors (D, N), scores (N,), scales (N,), image_size (2,) = width, height; scalar extras as attrs."""
    g.create_dataset("keypoints", data=features.keypoints.astype(np.float32))
    g.create_dataset("descriptors", data=features.descriptors.T.astype(np.float32))
    g.create_dataset("scores", data=features.scores.astype(np.float32))
    g.create_dataset("scales", data=features.scales.astype(np.float32))
    g.create_dataset("image_size", data=np.array(features.image_size, np.int64))
    for k, v in features.extra.items():
        if isinstance(v, (str, int, float, bool)):
            g.attrs[k] = v

class FeatureCacheError(ValueError):
    """A feature file made with another configuration, or unreadable."""


def _canonical(config: dict) -> str:
    return json.dumps(config, sort_keys=True, default=str)


class FeatureFile:
    """Open (or create) the feature file ``path`` for an extractor with ``config``.

    Raises :class:`FeatureCacheError` when the file exists with a different config and ``overwrite`` is
    False; with ``overwrite`` the old file is replaced.
    """

    def __init__(self, path: str | Path, config: dict, overwrite: bool = False):
        import h5py

        self.path = Path(path)
        self.config = _canonical(config)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            try:
                with h5py.File(self.path, "r") as f:
                    old = f.attrs.get("config")
            except OSError as e:
                if not overwrite:
                    raise FeatureCacheError(f"{self.path}: unreadable feature file ({e}); "
                                            "pass --overwrite to replace it") from None
                old = None
            if old != self.config:
                if not overwrite:
                    raise FeatureCacheError(
                        f"{self.path}: cached features were made with another configuration; pass --overwrite "
                        f"to replace them.\n  cached: {old}\n  now:    {self.config}")
                self.path.unlink()
        if not self.path.exists():
            with h5py.File(self.path, "w") as f:
                f.attrs["config"] = self.config
                f.attrs["format"] = FORMAT
                f.attrs["descriptor_metric"] = str(config.get("descriptor_metric", "l2"))
        self._h5 = h5py.File(self.path, "a")

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None

    def __enter__(self) -> "FeatureFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __contains__(self, name: str) -> bool:
        return name in self._h5 and "keypoints" in self._h5[name]

    def names(self) -> list[str]:
        return [k for k in self._h5.keys() if "keypoints" in self._h5[k]]

    def write(self, name: str, features: Features) -> None:
        if name in self._h5:
            del self._h5[name]
        g = self._h5.create_group(name)
        write_group(g, features)
        self._h5.flush()

    def read(self, name: str) -> Features:
        if name not in self:
            raise FeatureCacheError(f"{self.path}: no features for image {name!r}")
        g = self._h5[name]
        extra = {k: (v.item() if hasattr(v, "item") else v) for k, v in g.attrs.items()}
        extra.setdefault("metric", str(self._h5.attrs.get("descriptor_metric", "l2")))
        desc = np.asarray(g["descriptors"]).T
        return Features(np.asarray(g["keypoints"]), np.asarray(g["scales"]), np.asarray(g["scores"]), desc,
                        tuple(int(v) for v in np.asarray(g["image_size"])), extra)
