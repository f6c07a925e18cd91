"""Small real-format mission products for tests: renders of a shape with known poses, written as
PDS3 frames (attached label + raw data, detached label + raw data, detached label + FITS) whose
geometry keywords (RA/Dec/clock angle, SC_TARGET_POSITION_VECTOR, SC_SUN_POSITION_VECTOR) encode
the pose in the PDS3 conventions that ``astrofeat.data.missions.pds3`` reads."""
from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np

from astrofeat.data.missions.instruments import find_detector
from astrofeat.data.missions.spice import BODIES, utc_to_et
from astrofeat.geometry import Pose

START = dt.datetime(2005, 10, 13, 19, 13, 11)


def amica_camera(size: int):
    return find_detector("HAYABUSA", "AMICA").camera(size, size)


def orbit_poses(n: int, distance_m: float, lat_deg: float = 15.0, step_deg: float = 15.0) -> list[Pose]:
    poses = []
    for k in range(n):
        lon, lat = np.radians(k * step_deg), np.radians(lat_deg)
        p = distance_m * np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
        poses.append(Pose.look_at(p, np.zeros(3), np.array([0.0, 0.0, 1.0])))
    return poses


def label_geometry(pose: Pose, sun: np.ndarray, t: dt.datetime, body: str = "itokawa") -> dict[str, str]:
    """PDS3 geometry keywords of a pose (body frame) at UTC ``t``; display: lines down, samples right."""
    B = BODIES[body].rotation(utc_to_et(t))
    C = pose.R @ B  # J2000 -> camera
    b = C[2]
    ra = np.degrees(np.arctan2(b[1], b[0])) % 360
    dec = np.degrees(np.arcsin(b[2]))
    n = C @ np.array([0.0, 0.0, 1.0])
    clock = np.degrees(np.arctan2(n[0], -n[1])) % 360  # LINE_DISPLAY_DIRECTION = DOWN
    sc_trg = -(B.T @ np.asarray(pose.position)) / 1000.0
    sc_sun = B.T @ (np.asarray(sun) / np.linalg.norm(sun)) * 1.5e8
    f = lambda v: "(" + ", ".join(f"{x:.9f}" for x in v) + ") <km>"  # noqa: E731
    return {"RIGHT_ASCENSION": f"{ra:.10f} <deg>", "DECLINATION": f"{dec:.10f} <deg>",
            "CELESTIAL_NORTH_CLOCK_ANGLE": f"{clock:.10f} <deg>", "SC_TARGET_POSITION_VECTOR": f(sc_trg),
            "SC_SUN_POSITION_VECTOR": f(sc_sun), "LINE_DISPLAY_DIRECTION": "DOWN", "SAMPLE_DISPLAY_DIRECTION": "RIGHT"}


def _label(keys: dict[str, str], image_keys: dict[str, str]) -> str:
    lines = [f"{k:<30} = {v}" for k, v in keys.items()]
    lines.append("OBJECT                         = IMAGE")
    lines += [f"  {k:<28} = {v}" for k, v in image_keys.items()]
    lines += ["END_OBJECT                     = IMAGE", "END", ""]
    return "\r\n".join(lines)


def write_pds3(stem: Path, image: np.ndarray, pose: Pose | None, sun: np.ndarray, t: dt.datetime = START,
               kind: str = "attached", drop: tuple[str, ...] = (), override: dict | None = None,
               image_override: dict | None = None) -> Path:
    """Write ``image (H, W)`` as a PDS3 product; returns the label path.

    kind: ``attached`` (``<stem>.img``, MSB 16-bit with 4-byte line prefixes), ``detached`` (``.lbl``
    + ``.img`` LSB 16-bit), ``fits`` (``.lbl`` + ``.fit`` IEEE_REAL). ``drop``: keywords to leave out;
    ``override``/``image_override``: keywords to replace (for bad-input tests).
    """
    from astropy.io import fits

    stem = Path(stem)
    H, W = image.shape
    keys = {"PDS_VERSION_ID": "PDS3", "RECORD_TYPE": "FIXED_LENGTH", "RECORD_BYTES": "0", "FILE_RECORDS": "0",
            "^IMAGE": "0", "INSTRUMENT_HOST_NAME": '"HAYABUSA"', "INSTRUMENT_ID": "AMICA",
            "TARGET_NAME": '"25143 ITOKAWA"', "START_TIME": t.isoformat(timespec="milliseconds"),
            "STOP_TIME": (t + dt.timedelta(milliseconds=20)).isoformat(timespec="milliseconds")}
    if pose is not None:
        keys.update(label_geometry(pose, sun, t + dt.timedelta(milliseconds=10)))
    img_keys = {"LINES": str(H), "LINE_SAMPLES": str(W), "SAMPLE_TYPE": "MSB_INTEGER", "SAMPLE_BITS": "16"}
    if kind == "attached":
        img_keys["LINE_PREFIX_BYTES"] = "4"
        rec = 4 + 2 * W
        data = np.zeros((H, rec), np.uint8)
        data[:, 4:] = np.rint(image).astype(">i2").view(np.uint8).reshape(H, 2 * W)
        payload = data.tobytes()
    elif kind == "detached":
        img_keys["SAMPLE_TYPE"] = "LSB_INTEGER"
        rec = 2 * W
        payload = np.rint(image).astype("<i2").tobytes()
    elif kind == "fits":
        img_keys.update({"SAMPLE_TYPE": "IEEE_REAL", "SAMPLE_BITS": "32"})
        rec = 2880
    else:
        raise ValueError(kind)
    img_keys.update(image_override or {})
    keys.update(override or {})
    for k in drop:
        keys.pop(k, None)
        img_keys.pop(k, None)
    keys["RECORD_BYTES"] = str(rec)
    if kind == "attached":
        n_label = 1
        while True:
            keys["^IMAGE"] = str(n_label + 1)
            keys["FILE_RECORDS"] = str(n_label + H)
            text = _label(keys, img_keys).encode()
            if len(text) <= n_label * rec:
                break
            n_label += 1
        path = stem.with_suffix(".img")
        path.write_bytes(text.ljust(n_label * rec, b" ") + payload)
        return path
    if kind == "detached":
        keys["^IMAGE"] = f'("{stem.name.upper()}.IMG", 1)'
        keys["FILE_RECORDS"] = str(H)
        stem.with_suffix(".img").write_bytes(payload)
    else:
        hdu = fits.PrimaryHDU(np.asarray(image, ">f4"))
        hdu.writeto(stem.with_suffix(".fit"), overwrite=True)
        n_head = len(hdu.header.tostring()) // 2880
        keys["^IMAGE"] = f'("{stem.name.upper()}.FIT", {n_head + 1})'
        keys["FILE_RECORDS"] = str(stem.with_suffix(".fit").stat().st_size // 2880)
    path = stem.with_suffix(".lbl")
    path.write_text(_label(keys, img_keys))
    return path


def render_frames(renderer, n: int = 5, size: int = 320, distance_m: float = 5500.0, seed: int = 0):
    """``n`` renders around the body: ``(images DN float, poses, sun, camera)``; background level
    20 DN with noise so no row is black (sec. IV-A black-row filter), and 8 % multiplicative pixel
    texture so the brightest pixels spread as in real frames (sec. IV-A saturation filter)."""
    cam = amica_camera(size)
    poses = orbit_poses(n, distance_m)
    lon = np.radians(40.0)
    sun = np.array([np.cos(lon), np.sin(lon), 0.3])
    sun /= np.linalg.norm(sun)
    rng = np.random.default_rng(seed)
    images = []
    for pose in poses:
        rad = renderer.render(cam, pose, sun).radiance
        texture = rng.normal(1.0, 0.08, rad.shape)
        images.append(20.0 + 3000.0 * rad / 0.1 * texture + rng.normal(0, 2.0, rad.shape))
    return images, poses, sun, cam


def write_isis_cube(path: Path, image: np.ndarray, tile: int | None = None, override: dict | None = None,
                    drop: tuple[str, ...] = ()) -> Path:
    """A small attached-label ISIS cube of SignedWord ``image (H, W)`` (BandSequential, or ``Tile`` of
    ``tile x tile`` with zero padding at the edges) with a TAGCAMS-like NaifKeywords camera.
    ``override``: label lines ``{"Samples": "99"}`` replaced; ``drop``: label keys left out."""
    H, W = image.shape
    keys = {"Samples": str(W), "Lines": str(H), "Bands": "1", "Type": "SignedWord", "StartTime": "2020-03-03T21:30:31.138"}
    keys.update(override or {})
    fmt = "Tile" if tile else "BandSequential"
    tiles = f"    TileSamples = {tile}\n    TileLines   = {tile}\n" if tile else ""
    text = (f"Object = IsisCube\n  Object = Core\n    StartByte   = 4097\n    Format      = {fmt}\n{tiles}"
            "    Group = Dimensions\n" + "".join(f"      {k} = {keys[k]}\n" for k in ("Samples", "Lines", "Bands") if k not in drop)
            + "    End_Group\n    Group = Pixels\n" + (f"      Type = {keys['Type']}\n" if "Type" not in drop else "")
            + "      ByteOrder = Lsb\n      Base = 0.0\n      Multiplier = 1.0\n    End_Group\n  End_Object\n"
            "  Group = Instrument\n    InstrumentId = NAVCam\n    TargetName = Bennu\n"
            + (f"    StartTime = {keys['StartTime']}\n" if "StartTime" not in drop else "")
            + "  End_Group\n  Group = Kernels\n    NaifFrameCode = -64081\n  End_Group\nEnd_Object\n"
            "Object = Label\n  Bytes = 4096\nEnd_Object\nObject = NaifKeywords\n  INS-64081_FOCAL_LENGTH = 7.64\n"
            "  INS-64081_ITRANSS = (0.0, 454.5454545454, 0.0)\n  INS-64081_ITRANSL = (0.0, 0.0, -454.5454545454)\n"
            "  INS-64081_TRANSX = (0.0, 0.0022, 0.0)\n  INS-64081_TRANSY = (0.0, 0.0, -0.0022)\nEnd_Object\nEnd\n")
    data = np.asarray(image, "<i2")
    if tile:
        Hp, Wp = -(-H // tile) * tile, -(-W // tile) * tile
        pad = np.zeros((Hp, Wp), "<i2")
        pad[:H, :W] = data
        data = pad.reshape(Hp // tile, tile, Wp // tile, tile).transpose(0, 2, 1, 3)
    Path(path).write_bytes(text.encode().ljust(4096, b"\0") + data.tobytes())
    return Path(path)
