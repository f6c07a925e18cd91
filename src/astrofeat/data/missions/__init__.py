"""Readers of spacecraft image products, each returning a :class:`MissionImage` (sec. IV).

================================  ===========================================================
product                           reader
================================  ===========================================================
ISIS cube ``.cub`` (+ SPICE       :func:`read_isis` (pose from the attached tables)
tables), detached ISIS label
PDS3 label ``.lbl`` (detached,    :func:`read_pds3` (FITS or raw data; pose from the
FITS or raw) or attached          geometry keywords)
CSM / ALE ISD ``.json``/``.isd``  :func:`read_isd` (pose only)
PDS4 label ``.xml``               :func:`read_pds4` (image; pose from an ISD beside it)
SPC SUMFILE ``.SUM``              :func:`read_sumfile` (pose and landmarks only)
================================  ===========================================================

:func:`read_mission` picks the reader from a file's name and first bytes, passes text kernels
(``.ti``, ``.tf``, ``.tpc``) found beside it, and takes the pose from an ISD file beside a product
that has none. :func:`find_products` lists the products of a folder, leaving out the data files and
kernels that belong to a label. See docs/missions.md.
"""
from __future__ import annotations

from pathlib import Path

from astrofeat.data.missions.base import MissionImage, MissionReadError, OpenCVDistortion
from astrofeat.data.missions.csm import read_isd
from astrofeat.data.missions.isis import read_isis
from astrofeat.data.missions.pds3 import SurfaceFn, read_pds3
from astrofeat.data.missions.pds4 import read_pds4
from astrofeat.data.missions.sumfile import read_sumfile

__all__ = ["MissionImage", "MissionReadError", "OpenCVDistortion", "read_isd", "read_isis", "read_pds3", "read_pds4",
           "read_sumfile", "read_mission", "find_products", "product_kind"]

KERNEL_SUFFIXES = (".ti", ".tf", ".tpc", ".tls", ".tsc")
_DATA_SUFFIXES = (".fit", ".fits", ".fts", ".img", ".dat", ".raw", ".qub")


def _head(path: Path, n: int = 256) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except OSError:
        return b""


def product_kind(path: str | Path) -> str | None:
    """``isis``, ``pds3``, ``isd``, ``pds4``, ``sumfile`` or None (not a product: kernels, data files)."""
    path = Path(path)
    suf = path.suffix.lower()
    if suf in KERNEL_SUFFIXES:
        return None
    head = _head(path).lstrip()
    if head.startswith(b"Object = IsisCube") or head.startswith(b"Object=IsisCube"):
        return "isis"
    if head.startswith(b"PDS_VERSION_ID"):
        return "pds3"
    if suf in (".json", ".isd") and head.startswith(b"{"):
        return "isd"
    if suf == ".xml" and b"Product_" in _head(path, 4096):
        return "pds4"
    if suf == ".sum":
        return "sumfile"
    return None


def _kernels_beside(path: Path) -> list[Path]:
    return sorted(p for p in path.parent.iterdir() if p.suffix.lower() in (".ti", ".tf", ".tpc"))


def _isd_beside(path: Path) -> Path | None:
    for suf in (".isd", ".json"):
        for cand in (path.with_suffix(suf), path.parent / (path.stem.split("_isis")[0] + suf)):
            if cand.is_file() and cand != path and product_kind(cand) == "isd":
                return cand
    return None


def read_mission(path: str | Path, with_image: bool = True, surface: SurfaceFn | None = None,
                 body: str = "") -> MissionImage:
    """Read any supported product (module table). ``surface``: body surface function for PDS3
    latitude/longitude positions (default: the body's ellipsoid); ``body``: target name for products
    that do not name it (SUMFILEs)."""
    path = Path(path)
    if not path.is_file():
        raise MissionReadError(path, "file", "not found", "unreadable")
    kind = product_kind(path)
    if kind is None:
        raise MissionReadError(path, "file", "not a recognised product (ISIS, PDS3, PDS4, ISD, SUMFILE)", "unsupported")
    if kind == "isis":
        m = read_isis(path, kernels=_kernels_beside(path), isd=_isd_beside(path))
        if not with_image:
            m.image = None
    elif kind == "pds3":
        m = read_pds3(path, with_image=with_image, surface=surface, kernels=_kernels_beside(path))
    elif kind == "isd":
        m = read_isd(path)
    elif kind == "pds4":
        m = read_pds4(path)
        isd = _isd_beside(path)
        if isd is not None:
            other = read_isd(isd)
            m.pose, m.sun = other.pose, other.sun
    else:
        m = read_sumfile(path, body=body)
    if body and not m.body:
        m.body = body
    return m


def find_products(folder: str | Path) -> list[Path]:
    """Product files under ``folder`` (recursive, sorted), without the data files and kernels their
    labels point to, nor ISD files that only supply the pose of a product beside them."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith("."))
    products = [p for p in files if product_kind(p) is not None]
    stems = {p.with_suffix("") for p in products if product_kind(p) != "isd"}
    out = []
    for p in products:
        if product_kind(p) == "isd" and p.with_suffix("") in stems:
            continue  # supplies the pose of the label beside it
        out.append(p)
    return out


def unreadable_files(folder: str | Path) -> list[Path]:
    """Files under ``folder`` that are neither products nor files a product uses (data files named
    like a label, kernels): listed by ``astrofeat prepare`` as rejected, never dropped silently."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith("."))
    label_stems = {p.with_suffix("").name.lower() for p in files if product_kind(p) is not None}
    out = []
    for p in files:
        if product_kind(p) is not None or p.suffix.lower() in KERNEL_SUFFIXES:
            continue
        if p.suffix.lower() in _DATA_SUFFIXES and p.with_suffix("").name.lower() in label_stems:
            continue
        out.append(p)
    return out
