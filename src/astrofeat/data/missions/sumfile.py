"""Gaskell stereo-photoclinometry (SPC) SUMFILEs: one image's camera, pose, Sun and landmark pixels.

Layout (fixed order, values may use Fortran ``D`` exponents)::

    <image name>
    <UTC time, e.g. 2005 SEP 21 10:44:07.352>
    NPX NLN THRSH ...                 image width, height
    MMFL CTR_S CTR_L                  focal length (mm), principal point (1-based sample, line)
    SCOBJ (3)                         spacecraft -> body centre, body frame, km
    CX, CY, CZ (3 each)               camera axes in the body frame (CZ = boresight)
    SZ (3)                            unit vector towards the Sun, body frame
    K-MATRIX (6)                      focal plane mm -> pixels: s = k1 x + k2 y + k3, l = k4 x + k5 y + k6
    DISTORTION (4), SIGMA_VSO (3), SIGMA_PTG (3)
    LANDMARKS / <name> <sample> <line> ... / LIMB FITS / <name> <sample> <line> <residual> ... / END FILE

A body direction ``v`` images at ``x = MMFL (v.CX)/(v.CZ)``, ``y = MMFL (v.CY)/(v.CZ)``; pixels are
1-based (converted to 0-based here). Distortion is kept in ``extra`` but not applied (all zero in
the AMICA sample).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from astrofeat.data.missions.base import MissionImage, MissionReadError, camera_axes_from_focal_plane, flip_rows_camera
from astrofeat.data.missions.spice import parse_utc, utc_to_et
from astrofeat.geometry import Camera, Pose


def _floats(line: str, n: int, path: Path, key: str) -> np.ndarray:
    toks = re.findall(r"[-+]?\d*\.?\d+(?:[EeDd][-+]?\d+)?", line)
    if len(toks) < n:
        raise MissionReadError(path, key, f"expected {n} numbers, found {len(toks)} in {line.strip()!r}", "bad-value")
    return np.array([float(t.replace("D", "E").replace("d", "e")) for t in toks[:n]])


def read_sumfile(path: str | Path, body: str = "") -> MissionImage:
    """A pose-only :class:`MissionImage` from an SPC SUMFILE (``extra["landmarks"]`` and
    ``extra["limb_fits"]``: ``{name: (x, y)}`` 0-based pixel positions)."""
    path = Path(path)
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as e:
        raise MissionReadError(path, "file", f"cannot read ({e})", "unreadable") from None
    keys = ["NPX, NLN", "MMFL, CTR", "SCOBJ", "CX", "CY", "CZ", "SZ", "K-MATRIX"]
    found: dict[str, str] = {}
    for ln in lines[2:]:
        for k in keys:
            if k not in found and ln.rstrip().endswith(k) or (k == "NPX, NLN" and "NPX, NLN" in ln and k not in found):
                found[k] = ln
    for k in keys:
        if k not in found:
            raise MissionReadError(path, k, "missing keyword (line not found): truncated or not a SUMFILE",
                                   "missing-keyword" if len(lines) > 12 else "truncated")
    if len(lines) < 2:
        raise MissionReadError(path, "header", "fewer than 2 lines: truncated", "truncated")
    name = lines[0].strip()
    t = parse_utc(lines[1].strip(), f"{path}: line 2 (time)")
    npx, nln = (int(v) for v in _floats(found["NPX, NLN"], 2, path, "NPX, NLN"))
    mmfl, ctr_s, ctr_l = _floats(found["MMFL, CTR"], 3, path, "MMFL, CTR")
    scobj = _floats(found["SCOBJ"], 3, path, "SCOBJ")
    axes = np.stack([_floats(found[k], 3, path, k) for k in ("CX", "CY", "CZ")])
    sz = _floats(found["SZ"], 3, path, "SZ")
    kmat = _floats(found["K-MATRIX"], 6, path, "K-MATRIX")
    if abs(np.linalg.det(axes) - 1.0) > 1e-3:
        raise MissionReadError(path, "CX", f"camera axes CX, CY, CZ are not a rotation (det {np.linalg.det(axes):.4f})",
                               "bad-value")
    K = np.array([[kmat[0], kmat[1]], [kmat[3], kmat[4]]])
    T = np.linalg.inv(K)
    cam_from_sum, flipped = camera_axes_from_focal_plane((0, T[0, 0], T[0, 1]), (0, T[1, 0], T[1, 1]))
    fx, fy = mmfl * float(np.hypot(*K[0])), mmfl * float(np.hypot(*K[1]))
    camera = Camera(npx, nln, float(fx), float(fy), float(ctr_s + kmat[2] - 1.0), float(ctr_l + kmat[5] - 1.0))
    R_bc = cam_from_sum @ axes  # rows of ``axes`` are the SUMFILE camera axes in the body frame
    pose = Pose.from_matrix(R_bc, -scobj * 1000.0)

    def table(start: str, stop: tuple[str, ...]) -> dict[str, tuple[float, float]]:
        out: dict[str, tuple[float, float]] = {}
        on = False
        for ln in lines:
            s = ln.strip()
            if s.startswith(start):
                on = True
                continue
            if on and (s.startswith(stop) or not s):
                break
            if on:
                parts = s.split()
                if len(parts) >= 3:
                    x, y = float(parts[1]) - 1.0, float(parts[2]) - 1.0
                    out[parts[0]] = (x, nln - 1 - y) if flipped else (x, y)
        return out

    extra = {"landmarks": table("LANDMARKS", ("LIMB FITS", "END FILE")), "limb_fits": table("LIMB FITS", ("END FILE",)),
             "distortion": _floats(next((ln for ln in lines if ln.rstrip().endswith("DISTORTION")), "0 0 0 0"), 4, path,
                                   "DISTORTION").tolist(), "rows_flipped": flipped, "image_name": name}
    if flipped:
        camera = flip_rows_camera(camera)
    return MissionImage(id=path.stem, image=None, camera=camera, pose=pose, sun=sz, body=body, instrument="",
                        source=path, time=t.isoformat(), et=utc_to_et(t), extra=extra)
