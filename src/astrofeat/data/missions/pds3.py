"""PDS3 images with attached or detached labels, including FITS data files (NEAR MSI).

Label: ``pvl``; attached labels are read up to their ``END`` line. ``^IMAGE`` may be a record
number, a byte offset (``<BYTES>``), a file name, or ``(file, record)``; file names are matched
case-insensitively beside the label. Raw data: ``SAMPLE_TYPE`` (MSB/LSB/PC/VAX integer and real
types), ``SAMPLE_BITS``, ``LINE_PREFIX_BYTES``/``LINE_SUFFIX_BYTES``, ``SCALING_FACTOR``/``OFFSET``,
``MISSING_CONSTANT``/``INVALID_CONSTANT`` -> NaN. FITS data files are read with ``astropy.io.fits``
and must have the label's ``LINES x LINE_SAMPLES``. The stored array is the camera image (checked on
NEAR MSI: the lit limb of frame m0126865998 matches a ray-cast of eros_q64 only unflipped).

Pose, from the standard PDS3 geometry keywords, converted at this edge:

- orientation: NEAR MSI's ``EMECL_SC_QUATERNION`` (despite its name a SPICE quaternion J2000 ->
  ``NEAR_SC_BUS_PRIME``; its MSI boresight reproduces the label's RA/Dec to 1e-4 deg) times the MSI
  mount of ``msi15.ti``; otherwise ``RIGHT_ASCENSION``/``DECLINATION`` (J2000 boresight) with
  ``CELESTIAL_NORTH_CLOCK_ANGLE``, the direction of celestial north clockwise from "up" in the image
  as displayed by ``LINE_DISPLAY_DIRECTION``/``SAMPLE_DISPLAY_DIRECTION`` (MSI's quaternion and clock
  angle agree to 0.05 deg under this reading).
- position: ``SC_TARGET_POSITION_VECTOR`` (spacecraft -> target, km; J2000 unless
  ``COORDINATE_SYSTEM_NAME`` names a body-fixed frame), else the surface point at
  ``CENTER_LATITUDE``/``CENTER_LONGITUDE`` (planetocentric) minus ``SLANT_DISTANCE`` along the
  boresight. The longitude sense (east or west positive) is ``POSITIVE_LONGITUDE_DIRECTION`` where
  given, else the one whose camera-to-centre distance agrees with ``TARGET_CENTER_DISTANCE``.
- Sun: ``SUN_SC_POSITION_VECTOR`` (Sun -> spacecraft) or ``SC_SUN_POSITION_VECTOR`` (spacecraft -> Sun),
  J2000, km. Body rotation: IAU constants of ``TARGET_NAME`` (:mod:`.spice`) or a given ``.tpc``.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

import numpy as np

from astrofeat.data.missions.base import MissionImage, MissionReadError, parse_pvl, require, unit
from astrofeat.data.missions.instruments import find_detector
from astrofeat.data.missions.spice import (body_constants, normalize_body, parse_utc, radec_to_vector, read_text_kernel, rot_axis,
                                           utc_to_et)
from astrofeat.geometry import Pose, quat_to_matrix

# surface(direction (3,) unit, body frame) -> surface point (3,) in metres, or None
SurfaceFn = Callable[[np.ndarray], "np.ndarray | None"]

_SAMPLE_TYPES = {
    "MSB_INTEGER": ">i", "INTEGER": ">i", "SUN_INTEGER": ">i", "MAC_INTEGER": ">i",
    "LSB_INTEGER": "<i", "PC_INTEGER": "<i", "VAX_INTEGER": "<i",
    "MSB_UNSIGNED_INTEGER": ">u", "UNSIGNED_INTEGER": ">u", "SUN_UNSIGNED_INTEGER": ">u", "MAC_UNSIGNED_INTEGER": ">u",
    "LSB_UNSIGNED_INTEGER": "<u", "PC_UNSIGNED_INTEGER": "<u", "VAX_UNSIGNED_INTEGER": "<u",
    "IEEE_REAL": ">f", "FLOAT": ">f", "REAL": ">f", "SUN_REAL": ">f", "MAC_REAL": ">f", "PC_REAL": "<f",
}

# NEAR_SC_BUS_PRIME -> NEAR_MSI (boresight +z) as TKFRAME angles of msi15.ti v1.5b (USGS)
_MSI_TKFRAME = ((90.0, 2), (-179.972278, 1), (-0.082635, 2))


def _msi_mount() -> np.ndarray:
    m = np.eye(3)
    for ang, ax in _MSI_TKFRAME:
        m = rot_axis(ax, -ang) @ m
    return m


def _text_label(path: Path) -> str:
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 20)
    except OSError as e:
        raise MissionReadError(path, "label", f"cannot read ({e})", "unreadable") from None
    text = head.decode("latin-1")
    m = re.search(r"^\s*END\s*$", text, flags=re.M)
    if m is None:
        raise MissionReadError(path, "END", "label has no END line: truncated, or not a PDS3 label", "truncated")
    return text[: m.end()]


def load_pds3_label(path: str | Path):
    path = Path(path)
    text = _text_label(path)
    if "PDS_VERSION_ID" not in text[:2000]:
        raise MissionReadError(path, "PDS_VERSION_ID", "missing keyword: not a PDS3 label", "missing-keyword")
    try:
        return parse_pvl(text)
    except Exception as e:  # pvl's several parse errors
        raise MissionReadError(path, "label", f"not parseable as PDS3 PVL ({e})", "unreadable") from None


def _value(label, key: str):
    """Label value with ``"N/A"``/``UNK`` treated as absent (None)."""
    v = label.get(key)
    if v is None:
        return None
    if isinstance(v, str) and v.strip().upper() in ("N/A", "UNK", "NULL", ""):
        return None
    if isinstance(v, (list, tuple)):
        if any(isinstance(x, str) and x.strip().upper() in ("N/A", "UNK", "NULL") for x in v):
            return None
    return v


def _numbers(label, key: str, n: int, path: Path) -> np.ndarray | None:
    v = _value(label, key)
    if v is None:
        return None
    v = getattr(v, "value", v)  # "(x, y, z) <km>" is one Quantity holding the list
    if isinstance(v, (list, tuple)) and any(isinstance(x, str) for x in v):
        return None
    arr = np.asarray([unit(x) for x in (v if isinstance(v, (list, tuple)) else [v])], float)
    if arr.size != n:
        raise MissionReadError(path, key, f"has {arr.size} values, expected {n}", "bad-value")
    return arr


def _find_file(folder: Path, name: str, label_path: Path, key: str) -> Path:
    cand = folder / name
    if cand.is_file():
        return cand
    low = name.lower()
    for p in folder.iterdir():
        if p.name.lower() == low:
            return p
    raise MissionReadError(label_path, key, f"data file {name!r} not found beside the label", "missing-keyword")


def _image_pointer(label, path: Path) -> tuple[Path, int]:
    """(data file, byte offset) of ``^IMAGE``."""
    ptr = label.get("^IMAGE")
    if ptr is None:
        raise MissionReadError(path, "^IMAGE", "missing keyword", "missing-keyword")
    rec = int(_value(label, "RECORD_BYTES") or 0)
    fname, off = None, 1
    if isinstance(ptr, (list, tuple)):
        fname, off = str(ptr[0]), ptr[1] if len(ptr) > 1 else 1
    elif isinstance(ptr, str):
        fname = ptr
    else:
        off = ptr
    units = str(getattr(off, "units", "") or "").upper()
    off_v = int(unit(off))
    if units.startswith("BYTE"):
        offset = off_v - 1
    else:
        if rec <= 0 and off_v != 1:
            raise MissionReadError(path, "RECORD_BYTES", "missing keyword (needed for a record pointer)", "missing-keyword")
        offset = (off_v - 1) * rec
    data = path if fname is None else _find_file(path.parent, fname, path, "^IMAGE")
    return data, offset


def read_pds3_image(path: Path, label) -> np.ndarray:
    """The ``IMAGE`` object (band 1) as ``(LINES, LINE_SAMPLES)`` float32."""
    obj = require(label, "IMAGE", path)
    lines, samples = int(require(obj, "LINES", path, "IMAGE/")), int(require(obj, "LINE_SAMPLES", path, "IMAGE/"))
    data, offset = _image_pointer(label, path)
    stype = str(require(obj, "SAMPLE_TYPE", path, "IMAGE/")).upper()
    bits = int(require(obj, "SAMPLE_BITS", path, "IMAGE/"))
    if bits % 8 or bits not in (8, 16, 32, 64):
        raise MissionReadError(path, "IMAGE/SAMPLE_BITS", f"{bits} is not 8, 16, 32 or 64", "unsupported")
    size = data.stat().st_size
    is_fits = data.suffix.lower() in (".fit", ".fits", ".fts") or _starts_fits(data)
    if is_fits:
        need = offset + lines * samples * bits // 8
        if need > size:
            raise MissionReadError(data, "IMAGE", f"{samples}x{lines} x {bits} bits from byte {offset + 1} needs {need} "
                                   f"bytes, the file has {size}: truncated", "truncated")
        from astropy.io import fits

        try:
            with fits.open(data, memmap=False) as hdul:
                arr = np.asarray(hdul[0].data)
        except Exception as e:  # astropy raises OSError / VerifyError / TypeError
            raise MissionReadError(data, "FITS", f"unreadable ({e})", "unreadable") from None
        if arr.ndim != 2 or arr.shape != (lines, samples):
            raise MissionReadError(path, "IMAGE/LINES", f"label says {samples}x{lines} but the FITS array is "
                                   f"{'x'.join(map(str, arr.shape[::-1]))}", "size-mismatch")
        img = arr.astype(np.float64)
    else:
        if stype not in _SAMPLE_TYPES:
            raise MissionReadError(path, "IMAGE/SAMPLE_TYPE", f"{stype!r} is not supported", "unsupported")
        code = _SAMPLE_TYPES[stype]
        if code[1] == "f" and bits not in (32, 64):
            raise MissionReadError(path, "IMAGE/SAMPLE_BITS", f"{bits}-bit reals are not IEEE", "unsupported")
        dt = np.dtype(f"{code}{bits // 8}")
        prefix = int(obj.get("LINE_PREFIX_BYTES", 0))
        suffix = int(obj.get("LINE_SUFFIX_BYTES", 0))
        row = prefix + samples * dt.itemsize + suffix
        need = offset + lines * row
        if need > size:
            raise MissionReadError(data, "IMAGE", f"{samples}x{lines} {stype} from byte {offset + 1} needs {need} bytes, "
                                   f"the file has {size}: truncated, or the label's sizes disagree with the data",
                                   "truncated")
        raw = np.fromfile(data, dtype=np.uint8, count=lines * row, offset=offset).reshape(lines, row)
        img = raw[:, prefix:prefix + samples * dt.itemsize].copy().view(dt).reshape(lines, samples).astype(np.float64)
    bad = np.zeros(img.shape, bool)
    for key in ("MISSING_CONSTANT", "INVALID_CONSTANT", "NULL", "CORE_NULL"):
        v = _value(obj, key)
        if v is not None and not isinstance(v, str):
            try:
                bad |= img == float(unit(v))
            except (TypeError, ValueError):
                pass
    scale = float(unit(_value(obj, "SCALING_FACTOR") or 1.0))
    off = float(unit(_value(obj, "OFFSET") or 0.0))
    img = img * scale + off
    img[bad] = np.nan
    return img.astype(np.float32)


def _starts_fits(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(9) == b"SIMPLE  ="


def orientation_from_radec(ra_deg: float, dec_deg: float, clock_deg: float, line_up: bool = True,
                           sample_right: bool = True) -> np.ndarray:
    """J2000 -> camera matrix (3, 3) from the boresight RA/Dec and the celestial-north clock angle
    (clockwise from display "up"; ``line_up``: lines increase upwards on display)."""
    z = radec_to_vector(ra_deg, dec_deg)
    north = np.array([0.0, 0.0, 1.0]) - z[2] * z
    if np.linalg.norm(north) < 1e-9:
        raise ValueError("boresight at a celestial pole: the clock angle does not fix the roll")
    e1 = north / np.linalg.norm(north)
    e2 = np.cross(z, e1)
    th = np.radians(clock_deg)
    n_u = np.sin(th) * (1.0 if sample_right else -1.0)
    n_v = np.cos(th) * (1.0 if line_up else -1.0)
    x = n_u * e1 - n_v * e2
    y = np.cross(z, x)
    return np.stack([x, y, z])


def ellipsoid_surface(radii_km) -> SurfaceFn:
    """Surface point along a direction from the centre on a triaxial ellipsoid (metres)."""
    a = np.asarray(radii_km, float) * 1000.0

    def surface(d: np.ndarray) -> np.ndarray:
        d = np.asarray(d, float)
        return d / np.sqrt(np.sum((d / a) ** 2))

    return surface


def read_pds3(path: str | Path, with_image: bool = True, surface: SurfaceFn | None = None,
              kernels: list[str | Path] | None = None) -> MissionImage:
    """A :class:`MissionImage` from a PDS3 label (attached or detached, module doc).

    with_image: False reads only the label (orientation/pose; ``image`` None). surface: body
    surface along a body-frame direction (metres) for the latitude/longitude position; default the
    body's triaxial ellipsoid. kernels: text kernels (``.tpc``) for bodies not built in.
    """
    path = Path(path)
    label = load_pds3_label(path)
    host = str(_value(label, "INSTRUMENT_HOST_NAME") or _value(label, "INSTRUMENT_HOST_ID") or
               _value(label, "SPACECRAFT_NAME") or "")
    inst = str(_value(label, "INSTRUMENT_ID") or _value(label, "INSTRUMENT_NAME") or "")
    target = normalize_body(str(_value(label, "TARGET_NAME") or ""))
    obj = label.get("IMAGE")
    if obj is None:
        raise MissionReadError(path, "IMAGE", "missing keyword (no IMAGE object)", "missing-keyword")
    lines, samples = int(require(obj, "LINES", path, "IMAGE/")), int(require(obj, "LINE_SAMPLES", path, "IMAGE/"))
    det = find_detector(host, inst)
    if det is None:
        raise MissionReadError(path, "INSTRUMENT_ID", f"no camera model known for {host!r} {inst!r} "
                               "(see data/missions/instruments.py)", "unsupported")
    camera = det.camera(samples, lines)
    image = read_pds3_image(path, label) if with_image else None

    start = _value(label, "START_TIME")
    if start is None:
        raise MissionReadError(path, "START_TIME", "missing keyword", "missing-keyword")
    t0 = parse_utc(start, f"{path}: START_TIME")
    stop = _value(label, "STOP_TIME")
    t_mid = t0 + (parse_utc(stop, f"{path}: STOP_TIME") - t0) / 2 if stop is not None else t0
    et = utc_to_et(t_mid)

    pool: dict = {}
    for k in kernels or []:
        read_text_kernel(k, pool)
    consts = body_constants(target, pool or None)
    extra: dict = {"detector": det.name, "notes": []}

    cam_from_j2000 = None
    radec = [_value(label, k) for k in ("RIGHT_ASCENSION", "DECLINATION", "CELESTIAL_NORTH_CLOCK_ANGLE")]
    C_clock = None
    if all(v is not None for v in radec):
        C_clock = orientation_from_radec(*(unit(v) for v in radec),
                                         line_up=str(label.get("LINE_DISPLAY_DIRECTION", "DOWN")).upper() == "UP",
                                         sample_right=str(label.get("SAMPLE_DISPLAY_DIRECTION", "RIGHT")).upper() == "RIGHT")
    q = _numbers(label, "EMECL_SC_QUATERNION", 4, path)
    if det.name == "near-msi" and q is not None:
        cam_from_j2000 = _msi_mount() @ quat_to_matrix(q)
        if C_clock is not None:
            c = (np.trace(cam_from_j2000 @ C_clock.T) - 1) / 2
            extra["orientation_check_deg"] = float(np.degrees(np.arccos(np.clip(c, -1, 1))))
    elif C_clock is not None:
        cam_from_j2000 = C_clock
    if cam_from_j2000 is not None:
        extra["cam_from_j2000"] = cam_from_j2000.tolist()

    pose = sun = None
    body_from_j2000 = consts.rotation(et) if consts is not None else None
    if body_from_j2000 is None:
        extra["notes"].append(f"no rotation constants for target {target!r}: no pose")
    sun_v = _numbers(label, "SUN_SC_POSITION_VECTOR", 3, path)
    if sun_v is not None:
        sun_v = -sun_v
    else:
        sun_v = _numbers(label, "SC_SUN_POSITION_VECTOR", 3, path)
    if sun_v is not None and body_from_j2000 is not None:
        sun = body_from_j2000 @ sun_v
    if cam_from_j2000 is not None and body_from_j2000 is not None:
        R_bc = cam_from_j2000 @ body_from_j2000.T
        position = _position(label, path, R_bc, body_from_j2000, consts, surface, extra)
        if position is not None:
            pose = Pose.from_matrix(R_bc, position)
    return MissionImage(id=path.stem, image=image, camera=camera, pose=pose, sun=sun, body=target,
                        instrument=inst, source=path, time=t_mid.isoformat(), et=et, extra=extra)


def _position(label, path: Path, R_bc: np.ndarray, body_from_j2000: np.ndarray, consts, surface: SurfaceFn | None,
              extra: dict) -> np.ndarray | None:
    """Camera position (3,) in the body frame, metres, or None (module doc)."""
    v = _numbers(label, "SC_TARGET_POSITION_VECTOR", 3, path)
    if v is not None:
        frame = str(_value(label, "COORDINATE_SYSTEM_NAME") or "J2000").upper()
        fixed = "FIXED" in frame or frame.startswith("IAU_") or "BODY" in frame
        extra["position_source"] = f"SC_TARGET_POSITION_VECTOR ({'body-fixed' if fixed else 'J2000'})"
        return -(v if fixed else body_from_j2000 @ v) * 1000.0
    lat, lon, slant = (_value(label, k) for k in ("CENTER_LATITUDE", "CENTER_LONGITUDE", "SLANT_DISTANCE"))
    if lat is None or lon is None or slant is None:
        extra["notes"].append("no SC_TARGET_POSITION_VECTOR nor CENTER_LATITUDE/LONGITUDE + SLANT_DISTANCE: no pose")
        return None
    if surface is None:
        if consts is None or not np.all(np.isfinite(consts.radii_km)):
            return None
        surface = ellipsoid_surface(consts.radii_km)
        extra["notes"].append("surface point on the body's triaxial ellipsoid (no shape model given)")
    lat_r, lon_r, slant_m = np.radians(unit(lat)), np.radians(unit(lon)), unit(slant) * 1000.0
    boresight = R_bc[2]
    sense = str(_value(label, "POSITIVE_LONGITUDE_DIRECTION") or "").upper()
    senses = {"EAST": [1.0], "WEST": [-1.0]}.get(sense, [1.0, -1.0])
    tcd = _value(label, "TARGET_CENTER_DISTANCE")
    best = None
    for s in senses:
        d = np.array([np.cos(lat_r) * np.cos(s * lon_r), np.cos(lat_r) * np.sin(s * lon_r), np.sin(lat_r)])
        p = surface(d)
        if p is None:
            continue
        pos = np.asarray(p, float) - slant_m * boresight
        err = abs(np.linalg.norm(pos) - unit(tcd) * 1000.0) if tcd is not None else 0.0
        if best is None or err < best[0]:
            best = (err, s, pos)
    if best is None:
        return None
    extra["position_source"] = "CENTER_LATITUDE/LONGITUDE + SLANT_DISTANCE"
    extra["longitude_positive"] = "east" if best[1] > 0 else "west"
    if tcd is not None:
        extra["target_distance_error"] = float(best[0] / (unit(tcd) * 1000.0))
    return best[2]
