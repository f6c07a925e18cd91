"""Feature files in the hloc layout (DESIGN.md, "Feature files"): the one writer and reader.

One HDF5 file per extractor and dataset; one group per image name with ``keypoints (N, 2)``,
``descriptors (D, N)``, ``scores (N,)``, ``image_size (2,)`` (width, height) and ``scales (N,)``.
Image names may contain ``/`` (``sub/a.png``): they become nested groups, as in hloc, and ``f[name]``
reads them back. File attributes: ``config`` (the extractor's config JSON), ``descriptor_metric``,
``format``. A file made with another configuration is refused unless ``overwrite=True``, so cached
features from different settings are never mixed. ``astrofeat evaluate`` (its feature caches),
``astrofeat extract`` and ``astrofeat bench`` all write through :class:`FeatureFile`.

A file that survives being killed: each image's group is built under a hidden staging group
(:data:`STAGING`), complete with every dataset, and only then linked under its real name with one
HDF5 link move and flushed to disk, the HDF5 equivalent of write-to-temp-then-rename. A process killed
while writing leaves at most a staged group, which the next open deletes; a group under an image's
name is always complete, so a resumed run can trust "name in file" to mean "done". What HDF5 does not
promise: if the process dies in the middle of HDF5's own metadata write (a window of microseconds per
image) the file can be unreadable; reopening then fails with a message that says so and
``--overwrite`` starts again.

A full disk: HDF5 is not safe to use after one of its writes fails (the next call may crash the
process, and the library's own cleanup at exit may too), so before each image the space it needs
is first allocated, and released, in a scratch file beside the feature file. No room then is a
plain :class:`FeatureWriteError` (an ``OSError`` naming the file) raised before HDF5 writes
anything: the file is closed cleanly with every complete image in it. If HDF5 fails anyway (an
I/O error, or another process took the space in between), the handle is abandoned untouched in
:data:`ABANDONED` and the error raised; ``astrofeat`` then exits at once with status 2, before
HDF5 can touch the file again.
"""
from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np

from astrofeat.features import Features
from astrofeat.io import OutputError, output_error

FORMAT = "astrofeat-features-hloc-1"
STAGING = ".staging"  # group names never start with '.' in hloc files (image paths do not either)
# HDF5 metadata of one image's group (object headers, heap, B-tree nodes) is a few kB; keep a wide margin
RESERVE_OVERHEAD = 32 * 1024
ABANDONED: list = []  # (path, h5py file) whose write failed: kept referenced, never closed, flushed or freed


class FeatureWriteError(OutputError):
    """A feature file that could not be written (full disk, I/O error); the message names it."""


def reserve_space(path: Path, nbytes: int) -> None:
    """Raise ``OSError`` (ENOSPC, EDQUOT, EIO) unless ``nbytes`` can be allocated beside ``path`` now."""
    scratch = path.with_name(f".{path.name}.reserve")
    fd = os.open(scratch, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.posix_fallocate(fd, 0, int(nbytes))
    except OSError as e:
        if e.errno not in (errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP):
            raise
        st = os.statvfs(path.parent)  # no fallocate here: the free-block count is the next best thing
        if st.f_bavail * st.f_frsize < nbytes:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) from None
    finally:
        os.close(fd)
        os.unlink(scratch)


def _features_nbytes(features: Features) -> int:
    return sum(np.asarray(a).nbytes for a in (features.keypoints, features.descriptors, features.scores,
                                               features.scales)) + 16


def _dataset(g, name: str, data: np.ndarray) -> None:
    """A contiguous dataset ``name`` in group ``g`` holding ``data``: through h5py's low-level calls, the same
    file layout as ``g.create_dataset(name, data=data)`` in about half its time (0.3-0.4 ms per image saved
    when extracting; the high-level call is kept for empty arrays)."""
    import h5py

    data = np.ascontiguousarray(data)
    if data.size == 0:
        g.create_dataset(name, data=data)
        return
    dset = h5py.h5d.create(g.id, name.encode(), h5py.h5t.py_create(data.dtype), h5py.h5s.create_simple(data.shape))
    dset.write(h5py.h5s.ALL, h5py.h5s.ALL, data)


def write_group(g, features: Features) -> None:
    """Fill the h5py group ``g`` with one image's features in hloc's layout: keypoints (N, 2),
    descriptors (D, N), scores (N,), scales (N,), image_size (2,) = width, height; scalar extras as attrs."""
    _dataset(g, "keypoints", features.keypoints.astype(np.float32))
    _dataset(g, "descriptors", features.descriptors.T.astype(np.float32))
    _dataset(g, "scores", features.scores.astype(np.float32))
    _dataset(g, "scales", features.scales.astype(np.float32))
    _dataset(g, "image_size", np.array(features.image_size, np.int64))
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
        self._h5 = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise output_error(self.path.parent, e, "cannot create the folder") from None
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
            try:
                reserve_space(self.path, RESERVE_OVERHEAD)
                with h5py.File(self.path, "w") as f:
                    f.attrs["config"] = self.config
                    f.attrs["format"] = FORMAT
                    f.attrs["descriptor_metric"] = str(config.get("descriptor_metric", "l2"))
            except OSError as e:
                self.path.unlink(missing_ok=True)  # a file without its config would be refused next time
                raise FeatureWriteError(e.errno, f"{self.path}: cannot create the feature file "
                                                 f"({e.strerror or e})") from None
        try:
            self._h5 = h5py.File(self.path, "a")
        except OSError as e:
            raise FeatureWriteError(e.errno, f"{self.path}: cannot open the feature file for writing ({e})") from None
        if STAGING in self._h5:  # left over from a killed run: never linked, so never counted as done
            del self._h5[STAGING]
            self._h5.flush()

    def close(self) -> None:
        if self._h5 is not None:
            if STAGING in self._h5 and len(self._h5[STAGING]) == 0:
                del self._h5[STAGING]
            self._h5.close()
            self._h5 = None

    def __enter__(self) -> "FeatureFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __contains__(self, name: str) -> bool:
        return not name.startswith(STAGING) and name in self._h5 and "keypoints" in self._h5[name]

    def names(self) -> list[str]:
        """Every image name in the file, nested groups included (``sub/a.png``)."""
        import h5py

        found: list[str] = []

        def visit(name: str, obj) -> None:
            if isinstance(obj, h5py.Group) and "keypoints" in obj and not name.startswith(STAGING):
                found.append(name)

        self._h5.visititems(visit)
        return found

    def write(self, name: str, features: Features) -> None:
        """Write the group of image ``name`` (keypoints (N, 2), descriptors (D, N), scores (N,),
        scales (N,), image_size (2,) = width, height; all-or-nothing, then flushed); replaces an
        existing one. Raises :class:`FeatureWriteError` naming the file when the disk is full or a
        write fails."""
        if not name or name.startswith(STAGING) or name.startswith("/"):
            raise ValueError(f"{self.path}: invalid image name {name!r}")
        if self._h5 is None:
            raise FeatureWriteError(errno.EBADF, f"{self.path}: feature file is closed")
        need = 2 * _features_nbytes(features) + RESERVE_OVERHEAD
        try:
            reserve_space(self.path, need)
        except OSError as e:
            # HDF5 has written nothing yet: the file is intact and closes cleanly with what it holds
            raise FeatureWriteError(e.errno, f"{self.path}: no room for the features of image {name!r} "
                                             f"({e.strerror or e}, about {need // 1024} kB needed); the "
                                             f"{len(self.names())} image(s) already in the file are kept; free "
                                             f"some space and run the same command again to continue") from None
        try:
            self._write_staged(name, features)
        except (OSError, RuntimeError) as e:
            ABANDONED.append((self.path, self._h5))
            self._h5 = None
            raise FeatureWriteError(getattr(e, "errno", None) or errno.EIO,
                                    f"{self.path}: writing the features of image {name!r} failed ({e}); "
                                    f"images written before are kept unless HDF5 left the file unreadable "
                                    f"(then --overwrite starts again)") from None

    def _write_staged(self, name: str, features: Features) -> None:
        stage = self._h5.require_group(STAGING)
        tmp = f"{len(stage)}"
        if tmp in stage:
            del stage[tmp]
        g = stage.create_group(tmp)
        write_group(g, features)
        self._h5.flush()  # the data is on disk before the name points at it
        if name in self._h5:
            del self._h5[name]
        self._h5.move(f"{STAGING}/{tmp}", name)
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
