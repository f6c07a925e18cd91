"""ISIS cubes (``.cub``, attached label) and detached ISIS labels, with their SPICE tables.

The label is parsed with ``pvl``. The core is read from its ``StartByte`` (1-based) as ``Tile`` or
``BandSequential`` data of ``UnsignedByte``, ``SignedWord``, ``UnsignedWord``, ``SignedInteger``,
``Real`` or ``Double`` pixels, ``value = raw * Multiplier + Base``; ISIS special pixels (Null, Lrs,
Lis) become NaN and saturated ones (His, Hrs) the image's largest valid value. Only band 1 is kept.

Pose at the image time from the attached tables (binary records laid out by the label's ``Field``
groups; several records are interpolated at the image's ephemeris time):

- ``InstrumentPointing`` ``J2000Q0..3``: SPICE quaternion J2000 -> ``TimeDependentFrames[0]``;
  ``ConstantRotation`` (row-major) then takes that frame into the instrument frame.
- ``BodyRotation``: J2000 -> body-fixed; ``InstrumentPosition``/``SunPosition``: spacecraft and Sun
  relative to the body centre, J2000, km.
- The instrument frame's pixel axes come from ``TRANSX``/``TRANSY`` (:func:`camera_axes_from_focal_plane`);
  where sample, line and boresight are left-handed (MSI, TAGCAMS, MapCam) the rows are reversed
  so the array is a proper camera image.

Intrinsics from the label's ``NaifKeywords`` (or text kernels beside a detached label):
``OPENCV_OD_F``/``OPENCV_OD_C`` and ``OPENCV_OD_K``/``OD_P`` where the OpenCV model is given
(TAGCAMS), else ``FOCAL_LENGTH`` x ``ITRANSS``/``ITRANSL`` pixels per mm with the principal point at
``BORESIGHT_SAMPLE``/``LINE`` (1-based), ``CCD_CENTER`` (0-based) or the detector centre. An
``AlphaCube`` group (reduced or cropped cubes) maps the detector intrinsics onto the cube's pixels.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from astrofeat.data.missions.base import (MissionImage, MissionReadError, OpenCVDistortion, camera_axes_from_focal_plane,
                                          flip_rows_camera, parse_pvl, pose_from_j2000, require, unit)
from astrofeat.data.missions.spice import normalize_body, parse_utc, read_text_kernel, utc_to_et
from astrofeat.geometry import Camera, quat_normalize, quat_to_matrix

_PIXEL_TYPES = {"UnsignedByte": "u1", "SignedWord": "i2", "UnsignedWord": "u2", "SignedInteger": "i4",
                "Real": "f4", "Double": "f8"}
_FIELD_TYPES = {"Double": ("f8", 8), "Real": ("f4", 4), "Integer": ("i4", 4), "Text": ("S1", 1)}


def _load_label(path: Path):
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 20)
    except OSError as e:
        raise MissionReadError(path, "label", f"cannot read ({e})", "unreadable") from None
    text = head.split(b"\x00", 1)[0].decode("latin-1")
    m = re.search(r"^End\s*$", text, flags=re.M)
    if m is None:
        raise MissionReadError(path, "label", "no 'End' line: the label is truncated or not an ISIS label", "truncated")
    try:
        return parse_pvl(text[: m.end()])
    except Exception as e:  # pvl raises several parse error types
        raise MissionReadError(path, "label", f"not parseable as PVL ({e})", "unreadable") from None


def _objects(label, kind: str) -> list:
    return [v for k, v in label.items() if k == kind]


def read_isis_core(path: Path, label) -> np.ndarray:
    """Band 1 of an attached ISIS core as ``(lines, samples)`` float32 (specials handled as above)."""
    cube = require(label, "IsisCube", path)
    core = require(cube, "Core", path, "IsisCube/")
    dims = require(core, "Dimensions", path, "Core/")
    ns, nl, nb = (int(require(dims, k, path, "Dimensions/")) for k in ("Samples", "Lines", "Bands"))
    pix = require(core, "Pixels", path, "Core/")
    ptype = str(require(pix, "Type", path, "Pixels/"))
    if ptype not in _PIXEL_TYPES:
        raise MissionReadError(path, "Pixels/Type", f"{ptype!r} is not one of {sorted(_PIXEL_TYPES)}", "unsupported")
    order = str(pix.get("ByteOrder", "Lsb"))
    dt = np.dtype(_PIXEL_TYPES[ptype]).newbyteorder("<" if order == "Lsb" else ">")
    fmt = str(core.get("Format", "Tile"))
    start = int(require(core, "StartByte", path, "Core/")) - 1
    if fmt == "Tile":
        ts, tl = int(require(core, "TileSamples", path, "Core/")), int(require(core, "TileLines", path, "Core/"))
    elif fmt == "BandSequential":
        ts, tl = ns, nl
    else:
        raise MissionReadError(path, "Core/Format", f"{fmt!r} is not Tile or BandSequential", "unsupported")
    nts, ntl = -(-ns // ts), -(-nl // tl)
    nbytes = nts * ntl * ts * tl * nb * dt.itemsize
    size = path.stat().st_size
    if start + nbytes > size:
        raise MissionReadError(path, "Core/StartByte", f"core of {ns}x{nl}x{nb} {ptype} needs bytes {start + 1}.."
                               f"{start + nbytes} but the file has {size}: truncated, or the label's sizes disagree "
                               "with the data", "truncated")
    band_bytes = nts * ntl * ts * tl * dt.itemsize
    raw = np.fromfile(path, dtype=dt, count=band_bytes // dt.itemsize, offset=start)
    tiles = raw.reshape(ntl, nts, tl, ts).transpose(0, 2, 1, 3).reshape(ntl * tl, nts * ts)[:nl, :ns]
    img = tiles.astype(np.float64)
    if ptype == "Real":
        # specials: Null 0xFF7FFFFB, Lrs ..FC, Lis ..FD, His ..FE, Hrs ..FF
        bits = np.ascontiguousarray(tiles, dtype="<f4").view("<u4")
        special = (bits >= 0xFF7FFFFA) & (bits <= 0xFF7FFFFF)
        high = (bits == 0xFF7FFFFE) | (bits == 0xFF7FFFFF)
    elif ptype == "Double":
        special = img < -1.79e308
        high = np.zeros_like(special)
    elif ptype == "SignedWord":
        special = tiles <= -32764
        high = special & (tiles >= -32765)
    elif ptype == "UnsignedWord":
        special = (tiles <= 2) | (tiles >= 65534)
        high = tiles >= 65534
    elif ptype == "UnsignedByte":
        special = (tiles == 0) | (tiles == 255)
        high = tiles == 255
    else:
        special = tiles <= np.iinfo(np.int32).min + 4
        high = np.zeros_like(special)
    img = img * float(pix.get("Multiplier", 1.0)) + float(pix.get("Base", 0.0))
    valid = ~special
    img[special] = np.nan
    if high.any() and valid.any():
        img[high] = np.nanmax(img[valid])
    return img.astype(np.float32)


def read_isis_table(path: Path, table) -> dict[str, np.ndarray]:
    """Columns ``{name: (records, size)}`` of an attached ISIS table (field layout from the label)."""
    name = table.get("Name", "?")
    fields = _objects(table, "Field")
    if not fields:
        raise MissionReadError(path, f"Table {name}", "has no Field groups", "missing-keyword")
    order = "<" if str(table.get("ByteOrder", "Lsb")) == "Lsb" else ">"
    dtype = []
    for f in fields:
        ftype = str(require(f, "Type", path, f"Table {name}/Field/"))
        if ftype not in _FIELD_TYPES:
            raise MissionReadError(path, f"Table {name}/Field {f.get('Name')}", f"type {ftype!r} unsupported", "unsupported")
        size = int(f.get("Size", 1))
        code, _ = _FIELD_TYPES[ftype]
        dtype.append((str(f["Name"]), (order + code) if code != "S1" else f"S{size}", (size,) if code != "S1" else ()))
    dt = np.dtype(dtype)
    records = int(require(table, "Records", path, f"Table {name}/"))
    nbytes = int(require(table, "Bytes", path, f"Table {name}/"))
    if records * dt.itemsize != nbytes:
        raise MissionReadError(path, f"Table {name}/Bytes", f"{nbytes} bytes but {records} records of {dt.itemsize} "
                               "bytes described by its fields", "size-mismatch")
    start = int(require(table, "StartByte", path, f"Table {name}/")) - 1
    size = path.stat().st_size
    if start + nbytes > size:
        raise MissionReadError(path, f"Table {name}/StartByte", f"table needs bytes {start + 1}..{start + nbytes} but the "
                               f"file has {size}: truncated", "truncated")
    rec = np.fromfile(path, dtype=dt, count=records, offset=start)
    return {n: np.asarray(rec[n], np.float64).reshape(records, -1) for n in dt.names if dt[n].kind != "S"}


def _interp_quat(t: np.ndarray, q: np.ndarray, et: float) -> np.ndarray:
    if len(t) == 1:
        return q[0]
    i = int(np.clip(np.searchsorted(t, et) - 1, 0, len(t) - 2))
    a = float(np.clip((et - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0))
    q0, q1 = q[i], q[i + 1] * (1 if np.dot(q[i], q[i + 1]) >= 0 else -1)
    return quat_normalize((1 - a) * q0 + a * q1)  # nlerp: records are close in time


def _interp_vec(t: np.ndarray, v: np.ndarray, et: float) -> np.ndarray:
    if len(t) == 1:
        return v[0]
    return np.array([np.interp(et, t, v[:, k]) for k in range(v.shape[1])])


def _rotation_table(path: Path, cols: dict, table, et: float) -> np.ndarray:
    """J2000 -> frame matrix of a rotation table at ``et`` (constant rotation applied)."""
    q = np.concatenate([cols[f"J2000Q{i}"] for i in range(4)], axis=1)
    t = cols["ET"][:, 0] if "ET" in cols else np.zeros(len(q))
    R = quat_to_matrix(_interp_quat(t, q, et))
    if "ConstantRotation" in table:
        cr = np.asarray(table["ConstantRotation"], float)
        if cr.size != 9:
            raise MissionReadError(path, f"Table {table.get('Name')}/ConstantRotation", f"has {cr.size} values, expected 9",
                                   "bad-value")
        R = cr.reshape(3, 3) @ R
    return R


def _position_table(cols: dict, et: float) -> np.ndarray:
    v = np.concatenate([cols[k] for k in ("J2000X", "J2000Y", "J2000Z")], axis=1)
    t = cols["ET"][:, 0] if "ET" in cols else np.zeros(len(v))
    return _interp_vec(t, v, et)


def _kernel_pool(label, path: Path, kernels: list[Path] | None) -> dict:
    pool: dict = {}
    for k in kernels or []:
        read_text_kernel(k, pool)
    for obj in _objects(label, "NaifKeywords"):
        for k, v in obj.items():
            pool[str(k).upper()] = list(v) if isinstance(v, (list, tuple)) else v
    return pool


def camera_from_kernels(pool: dict, code: int, detector: tuple[int, int], path: Path,
                        ) -> tuple[Camera, OpenCVDistortion | None]:
    """Detector intrinsics (0-based pixels) and OpenCV distortion of instrument ``code`` (module doc)."""
    w, h = detector

    def get(name, default=None):
        return pool.get(f"INS{code}_{name}", default)

    model = str(get("DISTORTION_MODEL", "")).upper()
    if get("OPENCV_OD_F") is not None and get("OPENCV_OD_C") is not None:
        f = np.asarray(get("OPENCV_OD_F"), float)
        c = np.asarray(get("OPENCV_OD_C"), float)
        cam = Camera(w, h, float(f[0]), float(f[1]), float(c[0]), float(c[1]))
    else:
        fl = get("FOCAL_LENGTH")
        its, itl = get("ITRANSS"), get("ITRANSL")
        if fl is None:
            raise MissionReadError(path, f"INS{code}_FOCAL_LENGTH", "missing keyword (no camera model)", "missing-keyword")
        if its is None or itl is None:
            pitch = get("PIXEL_PITCH") or get("PIXEL_SIZE")
            if pitch is None:
                raise MissionReadError(path, f"INS{code}_ITRANSS", "missing keyword (no pixel scale)", "missing-keyword")
            pitch = np.atleast_1d(np.asarray(pitch, float))
            kx, ky = 1.0 / float(pitch[0]), 1.0 / float(pitch[-1])
            if kx > 1e4:  # pitch in metres or microns instead of mm: AMICA's kernel uses metres
                kx, ky = kx / 1000.0, ky / 1000.0
        else:
            kx, ky = float(np.hypot(its[1], its[2])), float(np.hypot(itl[1], itl[2]))
        fl = float(fl)
        if fl * max(kx, ky) < 0.5 * max(w, h):  # FOCAL_LENGTH in metres (TAGCAMS, AMICA): > 127 deg field
            fl *= 1000.0
        if get("BORESIGHT_SAMPLE") is not None and get("BORESIGHT_LINE") is not None:
            cx, cy = float(get("BORESIGHT_SAMPLE")) - 1.0, float(get("BORESIGHT_LINE")) - 1.0
        elif get("CCD_CENTER") is not None:
            cx, cy = (float(v) for v in np.asarray(get("CCD_CENTER"), float)[:2])
        else:
            cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        cam = Camera(w, h, fl * kx, fl * ky, cx, cy)
    dist = None
    if model == "OPENCV" and get("OPENCV_OD_K") is not None:
        k = list(np.asarray(get("OPENCV_OD_K"), float)) + [0.0, 0.0, 0.0]
        p = list(np.asarray(get("OPENCV_OD_P", [0.0, 0.0]), float)) + [0.0, 0.0]
        dist = OpenCVDistortion(k[0], k[1], p[0], p[1], k[2])
    return cam, dist


def _alpha_to_beta(cam: Camera, alpha, path: Path, shape: tuple[int, int]) -> Camera:
    """Detector intrinsics mapped onto a reduced/cropped cube (ISIS ``AlphaCube``, 1-based edges)."""
    a_s0, a_s1 = float(alpha["AlphaStartingSample"]), float(alpha["AlphaEndingSample"])
    a_l0, a_l1 = float(alpha["AlphaStartingLine"]), float(alpha["AlphaEndingLine"])
    bs, bl = int(alpha["BetaSamples"]), int(alpha["BetaLines"])
    if (bl, bs) != shape:
        raise MissionReadError(path, "AlphaCube/BetaSamples", f"says {bs}x{bl} but the cube is {shape[1]}x{shape[0]}",
                               "size-mismatch")
    sx, sy = bs / (a_s1 - a_s0), bl / (a_l1 - a_l0)
    return Camera(bs, bl, cam.fx * sx, cam.fy * sy, (cam.cx + 1.0 - a_s0) * sx - 0.5, (cam.cy + 1.0 - a_l0) * sy - 0.5)


def read_isis(path: str | Path, kernels: list[str | Path] | None = None, isd: str | Path | None = None) -> MissionImage:
    """A :class:`MissionImage` from an ISIS cube, or from a detached ISIS label (``image`` None).

    kernels: text kernels (``.ti``, ``.tf``, ``.tpc``) read before the label's own ``NaifKeywords``.
    isd: an ALE ISD JSON giving the pose where the label's tables are not attached.
    """
    path = Path(path)
    label = _load_label(path)
    cube = require(label, "IsisCube", path)
    core = require(cube, "Core", path, "IsisCube/")
    dims = require(core, "Dimensions", path, "Core/")
    ns, nl = int(require(dims, "Samples", path, "Dimensions/")), int(require(dims, "Lines", path, "Dimensions/"))
    inst = require(cube, "Instrument", path, "IsisCube/")
    instrument = str(inst.get("InstrumentId", ""))
    body = normalize_body(str(inst.get("TargetName", "")))
    kern = cube.get("Kernels", {})
    code = kern.get("NaifFrameCode") if kern else None
    pool = _kernel_pool(label, path, [Path(k) for k in (kernels or [])])
    if code is None:
        codes = sorted({int(m.group(1)) for k in pool for m in [re.match(r"INS(-\d+)_FOCAL_LENGTH", k)] if m})
        if len(codes) != 1:
            raise MissionReadError(path, "Kernels/NaifFrameCode", "missing keyword and no unique INS<code> in the kernels",
                                   "missing-keyword")
        code = codes[0]
    code = int(code)
    start = inst.get("StartTime")
    if start is None:
        raise MissionReadError(path, "Instrument/StartTime", "missing keyword", "missing-keyword")
    t_utc = parse_utc(start, f"{path}: Instrument/StartTime")
    exposure = inst.get("ExposureDuration")
    exp_s = 0.0
    if exposure is not None:
        units = str(getattr(exposure, "units", "") or "").lower()
        exp_s = unit(exposure) * (1e-3 if units.startswith("ms") or units.startswith("milli") else 1.0)
    et = float(unit(inst["EphemerisTime"])) if "EphemerisTime" in inst else utc_to_et(t_utc) + exp_s / 2

    detector = (ns, nl)
    alpha = cube.get("AlphaCube")
    if alpha is not None:
        detector = (int(alpha["AlphaSamples"]), int(alpha["AlphaLines"]))
    cam, dist = camera_from_kernels(pool, code, detector, path)
    if alpha is not None:
        cam = _alpha_to_beta(cam, alpha, path, (nl, ns))
    elif (cam.width, cam.height) != (ns, nl):
        cam = Camera(ns, nl, cam.fx, cam.fy, cam.cx, cam.cy)

    transx, transy = pool.get(f"INS{code}_TRANSX"), pool.get(f"INS{code}_TRANSY")
    notes = []
    if transx is None or transy is None:
        # x along samples, y along lines (the ALE default for such kernels, e.g. Hayabusa2 ONC)
        transx, transy = (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
        notes.append(f"no INS{code}_TRANSX/TRANSY: focal-plane x along samples, y along lines assumed")
    cam_from_inst, flipped = camera_axes_from_focal_plane(transx, transy)

    image = None
    attached = path.suffix.lower() == ".cub"  # a detached label (.lbl, .pvl) describes a cube not at hand
    if attached:
        image = read_isis_core(path, label)

    tables = {str(t.get("Name")): t for t in _objects(label, "Table")}
    pose = sun = None
    have = all(n in tables for n in ("InstrumentPointing", "InstrumentPosition", "BodyRotation"))
    if have and attached:
        cols = {n: read_isis_table(path, tables[n]) for n in tables if n in
                ("InstrumentPointing", "InstrumentPosition", "BodyRotation", "SunPosition")}
        for n in ("InstrumentPointing", "BodyRotation"):
            for k in ("J2000Q0", "J2000Q1", "J2000Q2", "J2000Q3"):
                if k not in cols[n]:
                    raise MissionReadError(path, f"Table {n}/Field {k}", "missing keyword", "missing-keyword")
        inst_from_j2000 = _rotation_table(path, cols["InstrumentPointing"], tables["InstrumentPointing"], et)
        body_from_j2000 = _rotation_table(path, cols["BodyRotation"], tables["BodyRotation"], et)
        pos = _position_table(cols["InstrumentPosition"], et)
        pose = pose_from_j2000(cam_from_inst @ inst_from_j2000, body_from_j2000, pos)
        if "SunPosition" in cols:
            sun = body_from_j2000 @ _position_table(cols["SunPosition"], et)  # body centre -> Sun
        frames = tables["InstrumentPointing"].get("TimeDependentFrames")
        if frames is not None and int(list(frames)[0]) != code and "ConstantRotation" not in tables["InstrumentPointing"]:
            notes.append(f"InstrumentPointing ends in frame {list(frames)[0]}, not the instrument {code}; taken as the "
                         "instrument frame")
    elif isd is not None:
        from astrofeat.data.missions.csm import read_isd

        other = read_isd(isd)
        pose, sun = other.pose, other.sun
    elif have:
        notes.append("SPICE tables are named in the label but their data is not attached (detached label)")

    if flipped:
        if image is not None:
            image = image[::-1].copy()
        cam = flip_rows_camera(cam)
        dist = dist.flipped_rows() if dist is not None else None
        notes.append("rows reversed: the ISIS focal-plane axes make the stored array a mirror view")
    return MissionImage(id=path.stem, image=image, camera=cam, pose=pose, sun=sun, body=body, instrument=instrument,
                        source=path, time=t_utc.isoformat(), et=et, distortion=dist,
                        extra={"naif_code": code, "rows_flipped": flipped, "notes": notes})
