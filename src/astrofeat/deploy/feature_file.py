"""A feature file (:class:`astrofeat.eval.cache.FeatureFile`, hloc layout) that survives being killed.

Each image's group is built under a hidden staging group (:data:`STAGING`), complete with every
dataset, and only then linked under its real name with one HDF5 link move and flushed to disk, the
HDF5 equivalent of write-to-temp-then-rename (the staged write itself lives in
:class:`~astrofeat.eval.cache.FeatureFile`, which evaluation's caches share). A process killed while
writing leaves at most a staged group, which the next open deletes; a group under an image's name is
always complete, so a resumed run can trust "name in file" to mean "done". Image names may contain
``/`` (``sub/a.png``): they become nested groups, as in hloc, and ``f[name]`` reads them back. A full
disk is refused before HDF5 writes anything (:func:`~astrofeat.eval.cache.reserve_space`).

What HDF5 does not promise: if the process dies in the middle of HDF5's own metadata write (a
window of microseconds per image) the file can be unreadable; reopening then fails with a message
that says so and ``--overwrite`` starts again.
"""
from __future__ import annotations


from astrofeat.eval.cache import STAGING, FeatureFile
from astrofeat.features import Features

__all__ = ["AtomicFeatureFile", "STAGING"]


class AtomicFeatureFile(FeatureFile):
    """:class:`~astrofeat.eval.cache.FeatureFile` for image names that are paths (nested groups)."""

    def __contains__(self, name: str) -> bool:
        return not name.startswith(STAGING) and super().__contains__(name)

    def names(self) -> list[str]:
        """Every image name in the file, nested groups included (``sub/a.png``)."""
        found: list[str] = []

        def visit(name: str, obj) -> None:
            import h5py

            if isinstance(obj, h5py.Group) and "keypoints" in obj and not name.startswith(STAGING):
                found.append(name)

        self._h5.visititems(visit)
        return found

    def write(self, name: str, features: Features) -> None:
        """Write the group of image ``name`` (keypoints (N, 2), descriptors (D, N), scores (N,),
        scales (N,), image_size (2,) = width, height) and flush; replaces an existing one."""
        if not name or name.startswith(STAGING) or name.startswith("/"):
            raise ValueError(f"{self.path}: invalid image name {name!r}")
        super().write(name, features)
