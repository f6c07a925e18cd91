"""Image support data (ISD) JSON files as ALE writes them for CSM framing cameras.

Read keys (all SPICE-side, converted here): ``image_samples``/``image_lines``; ``focal_length_model.
focal_length`` (mm, or metres where that gives a > 127 deg field: AMICA's kernel is in metres);
``focal2pixel_samples``/``lines`` (pixels per focal-plane mm, the ISIS ``ITRANSS``/``ITRANSL``);
``detector_center`` (CSM image coordinates, first pixel centre at 0.5), ``starting_detector_*`` and
``detector_*_summing``; ``instrument_pointing`` (quaternions ``(w, x, y, z)`` J2000 -> the first time-
dependent frame, ``constant_rotation`` row-major into the sensor frame); ``body_rotation`` (J2000 ->
body-fixed); ``instrument_position``/``sun_position`` (relative to the body centre, J2000, km). The
quaternion order was checked on ``dawnfc_isd.json`` (boresight = the PDS3 label's RA/Dec to 1e-3 deg)
and the MSI ``.isd`` (body rotation = IAU model of Eros to 6e-14). Line-scan ISDs (``line_scan_rate``)
are read at their centre time and flagged ``extra["sensor"] = "line-scan"``: the pinhole model only
holds along one detector line.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from astrofeat.data.missions.base import (MissionImage, MissionReadError, OpenCVDistortion, camera_axes_from_focal_plane,
                                          flip_rows_camera, pose_from_j2000, require)
from astrofeat.geometry import Camera, quat_normalize, quat_to_matrix


def _at_time(times, values, et: float) -> np.ndarray:
    times = np.asarray(times, float)
    values = np.asarray(values, float)
    if len(values) == 1:
        return values[0]
    if values.shape[1] == 4:  # quaternions: nlerp between the bracketing records
        i = int(np.clip(np.searchsorted(times, et) - 1, 0, len(times) - 2))
        a = float(np.clip((et - times[i]) / (times[i + 1] - times[i]), 0, 1))
        q1 = values[i + 1] * (1 if np.dot(values[i], values[i + 1]) >= 0 else -1)
        return quat_normalize((1 - a) * values[i] + a * q1)
    return np.array([np.interp(et, times, values[:, k]) for k in range(values.shape[1])])


def _rotation(path: Path, block: dict, name: str, et: float) -> np.ndarray:
    q = require(block, "quaternions", path, f"{name}/")
    times = block.get("ephemeris_times", [et] * len(q))
    if len(times) != len(q):
        raise MissionReadError(path, f"{name}/ephemeris_times", f"{len(times)} times for {len(q)} quaternions",
                               "size-mismatch")
    R = quat_to_matrix(_at_time(times, q, et))
    cr = block.get("constant_rotation")
    if cr is not None:
        cr = np.asarray(cr, float)
        if cr.size != 9:
            raise MissionReadError(path, f"{name}/constant_rotation", f"{cr.size} values, expected 9", "bad-value")
        R = cr.reshape(3, 3) @ R
    return R


def _position(path: Path, block: dict, name: str, et: float) -> np.ndarray:
    p = require(block, "positions", path, f"{name}/")
    times = block.get("ephemeris_times", [et] * len(p))
    if len(times) != len(p):
        raise MissionReadError(path, f"{name}/ephemeris_times", f"{len(times)} times for {len(p)} positions",
                               "size-mismatch")
    return _at_time(times, p, et)


def read_isd(path: str | Path) -> MissionImage:
    """A pose-only :class:`MissionImage` (``image`` None) from an ALE ISD JSON file."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        raise MissionReadError(path, "file", f"cannot read ({e})", "unreadable") from None
    except json.JSONDecodeError as e:
        raise MissionReadError(path, "JSON", f"not valid JSON ({e}); truncated?", "truncated") from None
    if not isinstance(d, dict):
        raise MissionReadError(path, "JSON", "top level is not an object", "bad-value")
    ns, nl = int(require(d, "image_samples", path)), int(require(d, "image_lines", path))
    et = float(d["center_ephemeris_time"] if "center_ephemeris_time" in d else require(d, "starting_ephemeris_time", path))
    f = float(require(require(d, "focal_length_model", path), "focal_length", path, "focal_length_model/"))
    fs = np.asarray(require(d, "focal2pixel_samples", path), float)
    fl = np.asarray(require(d, "focal2pixel_lines", path), float)
    if fs.size != 3 or fl.size != 3:
        raise MissionReadError(path, "focal2pixel_samples", "expected 3 coefficients each for samples and lines", "bad-value")
    M = np.array([[fs[1], fs[2]], [fl[1], fl[2]]])  # pixel = M @ focal-plane (x, y)
    if abs(np.linalg.det(M)) < 1e-12:
        raise MissionReadError(path, "focal2pixel_samples", "singular focal-plane to pixel map", "bad-value")
    T = np.linalg.inv(M)  # focal plane = T @ pixel: columns are the focal-plane axes of +sample, +line
    sum_s = float(d.get("detector_sample_summing", 1) or 1)
    sum_l = float(d.get("detector_line_summing", 1) or 1)
    kx, ky = float(np.hypot(*M[0])) / sum_s, float(np.hypot(*M[1])) / sum_l
    if f * max(kx, ky) < 0.5 * max(ns, nl):  # focal length in metres
        f *= 1000.0
    dc = require(d, "detector_center", path)
    cs, cl = float(require(dc, "sample", path, "detector_center/")), float(require(dc, "line", path, "detector_center/"))
    cs = (cs - float(d.get("starting_detector_sample", 0))) / sum_s
    cl = (cl - float(d.get("starting_detector_line", 0))) / sum_l
    camera = Camera(ns, nl, f * kx, f * ky, cs - 0.5, cl - 0.5)
    cam_from_inst, flipped = camera_axes_from_focal_plane((0, T[0, 0], T[0, 1]), (0, T[1, 0], T[1, 1]))

    inst = _rotation(path, require(d, "instrument_pointing", path), "instrument_pointing", et)
    body = _rotation(path, require(d, "body_rotation", path), "body_rotation", et)
    pos = _position(path, require(d, "instrument_position", path), "instrument_position", et)
    pose = pose_from_j2000(cam_from_inst @ inst, body, pos)
    sun = None
    if "sun_position" in d:
        sun = body @ _position(path, d["sun_position"], "sun_position", et)
    dist = None
    od = d.get("optical_distortion", {})
    if "opencv" in od:
        c = list(np.asarray(od["opencv"].get("coefficients", []), float)) + [0.0] * 5
        dist = OpenCVDistortion(c[0], c[1], c[2], c[3], c[4])
    extra = {"sensor": "line-scan" if "line_scan_rate" in d else "frame", "rows_flipped": flipped,
             "distortion_model": sorted(od) if od else [], "notes": []}
    if od and dist is None:
        extra["notes"].append(f"distortion model {sorted(od)} not converted (pinhole used)")
    if flipped:
        camera = flip_rows_camera(camera)
        dist = dist.flipped_rows() if dist is not None else None
    name = str(d.get("name_sensor", ""))
    target = ""
    nk = d.get("naif_keywords", {})
    for k, v in nk.items():
        if k.startswith("OBJECT_") and k.endswith("_FRAME") and isinstance(v, str):
            target = v.replace("_FIXED", "").replace("IAU_", "").lower()
    return MissionImage(id=path.stem, image=None, camera=camera, pose=pose, sun=sun, body=target, instrument=name,
                        source=path, time="", et=et, distortion=dist, extra=extra)
