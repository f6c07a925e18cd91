"""PDS4 observational products (XML label + data file) through ``pds4_tools``.

The first ``Array_2D_Image`` (or ``Array_3D_Image``, band 0) is the image, with the label's scaling
applied by ``pds4_tools``; ``Special_Constants`` (missing/invalid/saturated) become NaN. Metadata:
``Observation_Area/Time_Coordinates/start_date_time`` (and ``stop_date_time``: mid time),
``Target_Identification/name``, the instrument ``Observing_System_Component``
and ``Investigation_Area/name`` (host). The camera model comes from
:mod:`astrofeat.data.missions.instruments`. PDS4 geometry (``geom:`` discipline) is not read: such
a product's pose comes from an ISD JSON beside it (``<stem>.json``, see :func:`read_mission`) or it
stays pose-less (synthetic H_rnd pairs at training time).
"""
from __future__ import annotations

import io
import xml.etree.ElementTree as ET
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np

from astrofeat.data.missions.base import MissionImage, MissionReadError
from astrofeat.data.missions.instruments import find_detector
from astrofeat.data.missions.spice import normalize_body, parse_utc, utc_to_et


def _text(root, path: str) -> str | None:
    el = root.find(path)
    return el.text.strip() if el is not None and el.text else None


def _strip_ns(root) -> None:
    for el in root.iter():
        if isinstance(el.tag, str) and "}" in el.tag:
            el.tag = el.tag.split("}", 1)[1]


def read_pds4(path: str | Path) -> MissionImage:
    """A :class:`MissionImage` (no pose) from a PDS4 label ``.xml`` and its image data file."""
    import pds4_tools

    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        raise MissionReadError(path, "XML", f"not a readable XML label ({e}); truncated?", "truncated") from None
    _strip_ns(root)
    if not root.tag.startswith("Product_"):
        raise MissionReadError(path, "Product_*", f"root element is {root.tag}, not a PDS4 product", "unsupported")
    arrays = [e for e in root.iter() if e.tag in ("Array_2D_Image", "Array_3D_Image")]
    if not arrays:
        raise MissionReadError(path, "Array_2D_Image", "missing keyword (no image array)", "missing-keyword")
    arr_el = arrays[0]
    axes = {(_text(a, "axis_name") or "").lower(): int(_text(a, "elements") or 0) for a in arr_el.findall("Axis_Array")}
    if len(axes) < 2:
        raise MissionReadError(path, f"{arr_el.tag}/Axis_Array", "needs two named axes", "missing-keyword")
    start = _text(root, "Observation_Area/Time_Coordinates/start_date_time")
    if start is None:
        raise MissionReadError(path, "Time_Coordinates/start_date_time", "missing keyword", "missing-keyword")
    t0 = parse_utc(start, f"{path}: start_date_time")
    stop = _text(root, "Observation_Area/Time_Coordinates/stop_date_time")
    t_mid = t0 + (parse_utc(stop, f"{path}: stop_date_time") - t0) / 2 if stop else t0
    target = normalize_body(_text(root, "Observation_Area/Target_Identification/name") or "")
    host = _text(root, "Observation_Area/Investigation_Area/name") or ""
    inst = ""
    for comp in root.findall("Observation_Area/Observing_System/Observing_System_Component"):
        kind = (_text(comp, "type") or "").lower()
        if kind == "instrument":
            inst = _text(comp, "name") or ""
        elif kind in ("spacecraft", "host") and not host:
            host = _text(comp, "name") or ""
    fname = _text(root, "File_Area_Observational/File/file_name")
    if fname is None:
        raise MissionReadError(path, "File/file_name", "missing keyword", "missing-keyword")
    data_file = path.parent / fname
    if not data_file.is_file():
        raise MissionReadError(path, "File/file_name", f"data file {fname!r} not found beside the label", "missing-keyword")
    quiet = io.StringIO()
    try:
        with redirect_stdout(quiet):
            struct = pds4_tools.read(str(path), quiet=True)
        image_structs = [s for s in struct.structures if s.is_array() and s.type in ("Array_2D_Image", "Array_3D_Image")]
        data = np.asarray(image_structs[0].data)
    except Exception as e:  # pds4_tools raises many types for short or malformed files
        raise MissionReadError(data_file, arr_el.tag, f"unreadable ({type(e).__name__}: {e}); truncated, or the label's "
                               "sizes disagree with the data", "truncated") from None
    if data.ndim == 3:
        data = data[0]
    expected = tuple(v for v in axes.values())[-2:]
    if data.shape != expected:
        raise MissionReadError(path, f"{arr_el.tag}/Axis_Array", f"label axes {expected} but the data is {data.shape}",
                               "size-mismatch")
    img = np.ma.filled(np.ma.asarray(data).astype(np.float64), np.nan)
    sc = arr_el.find("Special_Constants")
    if sc is not None:
        for k in ("missing_constant", "invalid_constant", "saturated_constant", "high_instrument_saturation",
                  "high_representation_saturation"):
            v = _text(sc, k)
            if v is not None:
                try:
                    img[np.asarray(data) == float(v)] = np.nan
                except ValueError:
                    pass
    det = find_detector(host, inst)
    if det is None:
        raise MissionReadError(path, "Observing_System_Component", f"no camera model known for {host!r} {inst!r}",
                               "unsupported")
    h, w = img.shape
    return MissionImage(id=path.stem, image=img.astype(np.float32), camera=det.camera(w, h), pose=None, sun=None,
                        body=target, instrument=inst, source=path, time=t_mid.isoformat(), et=utc_to_et(t_mid),
                        extra={"detector": det.name})
