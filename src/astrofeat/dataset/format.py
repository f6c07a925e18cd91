"""Pair dataset on disk, format version 1 (DESIGN.md, "Pair dataset on disk"; docs/dataset-format.md).

Layout under a dataset root::

    dataset.json              format name + version, name, creator, seed, counts, camera model(s)
    images/<id>.png           8-bit grayscale
    images.csv                one row per image (:class:`ImageRecord`)
    geometry/<id>.npz         optional: xyz (H, W, 3) float32 body-fixed metres (NaN = no surface),
                              depth (H, W) float32 metres along the optical axis, shadow (H, W) bool
    pairs.csv                 one row per pair (:class:`PairRecord`)
    flow/<image1>_<image2>.npz   flow (H1, W1, 2) float32: for each pixel of image 1 its sub-pixel
                              position (x, y) in image 2, NaN where it has none

Every file is written atomically, so a killed writer never leaves a half-written file that looks
complete. :func:`validate` names the file and the problem for everything it finds wrong.
"""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from astrofeat.geometry import Camera, Pose
from astrofeat.io import atomic_save_npz, atomic_write_text, read_image, write_png

FORMAT_NAME = "astrofeat-pairs"
FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")


class DatasetError(ValueError):
    """A dataset file that is missing or malformed; the message names the file."""


@dataclass
class ImageRecord:
    """One row of ``images.csv``. Angles in degrees, positions in metres (body-fixed frame)."""

    id: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    qw: float  # body-to-camera rotation, Hamilton (w, x, y, z)
    qx: float
    qy: float
    qz: float
    px: float  # camera position in the body frame
    py: float
    pz: float
    sun_x: float  # unit vector towards the Sun, body frame
    sun_y: float
    sun_z: float
    body: str = ""
    instrument: str = ""
    phase_deg: float = float("nan")

    @property
    def camera(self) -> Camera:
        return Camera(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    @property
    def pose(self) -> Pose:
        return Pose((self.qw, self.qx, self.qy, self.qz), (self.px, self.py, self.pz))

    @property
    def has_pose(self) -> bool:
        return all(math.isfinite(v) for v in (self.qw, self.qx, self.qy, self.qz, self.px, self.py, self.pz))

    @property
    def sun(self) -> np.ndarray:
        return np.array([self.sun_x, self.sun_y, self.sun_z])

    @classmethod
    def make(cls, id: str, camera: Camera, pose: Pose | None, sun: np.ndarray | None, body: str = "",
             instrument: str = "", phase_deg: float = float("nan")) -> "ImageRecord":
        nan = float("nan")
        q = pose.q_bc if pose is not None else (nan,) * 4
        p = pose.position if pose is not None else (nan,) * 3
        s = tuple(float(v) for v in sun) if sun is not None else (nan,) * 3
        return cls(id, camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy,
                   *map(float, q), *map(float, p), *s, body, instrument, float(phase_deg))


# Sec. V-B's light split: a pair is 'easy' where |alpha| < 20 and |beta| < 30 deg (eq. 17), else 'hard'.
LIGHT_EASY_ALPHA_DEG = 20.0
LIGHT_EASY_BETA_DEG = 30.0


def hard_light(alpha_deg: float, beta_deg: float, alpha_easy_deg: float = LIGHT_EASY_ALPHA_DEG,
               beta_easy_deg: float = LIGHT_EASY_BETA_DEG) -> bool:
    """Sec. V-B's 'hard' light change of eq. 17's angles: |alpha| >= alpha_easy or |beta| >= beta_easy;
    False for NaN (unknown) angles."""
    return bool(abs(alpha_deg) >= alpha_easy_deg or abs(beta_deg) >= beta_easy_deg)


@dataclass
class PairRecord:
    """One row of ``pairs.csv``.

    view_change_deg: angle between the two boresights. light_alpha_deg / light_beta_deg: the light
    change of eq. 17 (NaN where not known, e.g. real pairs). rel_distance: |d2 - d1| / d1 of the
    camera distances to the body centre. n_corr: pixels of image 1 with a correspondence.
    flow: path of the flow file relative to the root. split: train, val or test.
    """

    image1: str
    image2: str
    view_change_deg: float
    light_alpha_deg: float
    light_beta_deg: float
    rel_distance: float
    n_corr: int
    flow: str
    split: str = "train"

    def hard_light(self) -> bool:
        """True where the light change is sec. V-B's 'hard' (|alpha| >= 20 or |beta| >= 30 deg); False
        for the same Sun, easy light and an unknown (NaN) change."""
        return hard_light(self.light_alpha_deg, self.light_beta_deg)

    @property
    def name(self) -> str:
        return f"{self.image1}_{self.image2}"


def _fieldnames(cls) -> list[str]:
    return [f.name for f in fields(cls)]


def _parse_row(cls, row: dict, where: str):
    out = {}
    for f in fields(cls):
        if f.name not in row or row[f.name] is None:
            raise DatasetError(f"{where}: missing column '{f.name}'")
        raw = row[f.name]
        try:
            if f.type in ("int", int):
                out[f.name] = int(raw)
            elif f.type in ("float", float):
                out[f.name] = float(raw) if raw != "" else float("nan")
            else:
                out[f.name] = raw
        except ValueError:
            raise DatasetError(f"{where}: column '{f.name}' has value {raw!r}, expected {f.type}") from None
    return cls(**out)


def _cell(v):
    # repr of a Python float round-trips exactly; numpy scalars would print as 'np.float64(...)'
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, np.integer):
        return int(v)
    return v


def _write_csv(path: Path, cls, rows: Iterable) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_fieldnames(cls), lineterminator="\n")
    w.writeheader()
    for r in rows:
        d = asdict(r)
        w.writerow({k: _cell(v) for k, v in d.items()})
    atomic_write_text(path, buf.getvalue())


def flow_relpath(image1: str, image2: str) -> str:
    return f"flow/{image1}_{image2}.npz"


@dataclass
class DatasetInfo:
    """Contents of ``dataset.json``."""

    name: str
    creator: str
    seed: int | None = None
    num_images: int = 0
    num_pairs: int = 0
    cameras: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    format: str = FORMAT_NAME
    version: int = FORMAT_VERSION


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# key -> (what it must be, test); format and version are checked first, with their own messages
_INFO_SCHEMA = {
    "name": ("a string", lambda v: isinstance(v, str)),
    "creator": ("a string", lambda v: isinstance(v, str)),
    "num_images": ("a non-negative integer", lambda v: _is_int(v) and v >= 0),
    "num_pairs": ("a non-negative integer", lambda v: _is_int(v) and v >= 0),
    # a camera is an object of its model's fields, or (astrofeat prepare) a one-line description
    "cameras": ("an object of cameras by name", lambda v: isinstance(v, dict) and all(
        isinstance(c, (dict, str)) for c in v.values())),
}
_INFO_OPTIONAL = {
    "seed": ("an integer or null", lambda v: v is None or _is_int(v)),
    "extra": ("an object", lambda v: isinstance(v, dict)),
}


def check_info(d, meta: Path) -> None:
    """Raise :class:`DatasetError` naming ``meta`` and the key for the first key of ``dataset.json``
    that is missing or of the wrong type (docs/dataset-format.md, "dataset.json")."""
    if not isinstance(d, dict):
        raise DatasetError(f"{meta}: expected a JSON object, got {type(d).__name__}")
    if d.get("format") != FORMAT_NAME:
        raise DatasetError(f"{meta}: format is {d.get('format')!r}, expected {FORMAT_NAME!r}")
    if d.get("version") != FORMAT_VERSION:
        raise DatasetError(f"{meta}: format version {d.get('version')!r}, this reader knows {FORMAT_VERSION}")
    for key, (what, ok) in _INFO_SCHEMA.items():
        if key not in d:
            raise DatasetError(f"{meta}: required key {key!r} is missing (it must be {what})")
        if not ok(d[key]):
            raise DatasetError(f"{meta}: key {key!r} must be {what}, got {d[key]!r:.80}")
    for key, (what, ok) in _INFO_OPTIONAL.items():
        if key in d and not ok(d[key]):
            raise DatasetError(f"{meta}: key {key!r} must be {what}, got {d[key]!r:.80}")


class DatasetWriter:
    """Writes a pair dataset. Files go in atomically one by one; :meth:`finish` writes the indices last,
    so a dataset without ``dataset.json`` is recognisably unfinished."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        for sub in ("images", "geometry", "flow"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    def write_image(self, image_id: str, image: np.ndarray) -> Path:
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim != 2:
            raise ValueError(f"image {image_id}: expected (H, W) uint8, got {img.shape} {img.dtype}")
        return write_png(self.root / "images" / f"{image_id}.png", img)

    def write_geometry(self, image_id: str, xyz: np.ndarray, depth: np.ndarray, shadow: np.ndarray,
                       **extra: np.ndarray) -> Path:
        return atomic_save_npz(self.root / "geometry" / f"{image_id}.npz", xyz=np.asarray(xyz, np.float32),
                               depth=np.asarray(depth, np.float32), shadow=np.asarray(shadow, bool),
                               **extra)

    def write_flow(self, image1: str, image2: str, flow: np.ndarray) -> str:
        rel = flow_relpath(image1, image2)
        flow = np.asarray(flow, np.float32)
        if flow.ndim != 3 or flow.shape[2] != 2:
            raise ValueError(f"flow {rel}: expected (H, W, 2), got {flow.shape}")
        atomic_save_npz(self.root / rel, flow=flow)
        return rel

    def finish(self, info: DatasetInfo, images: list[ImageRecord], pairs: list[PairRecord]) -> None:
        info.num_images, info.num_pairs = len(images), len(pairs)
        _write_csv(self.root / "images.csv", ImageRecord, images)
        _write_csv(self.root / "pairs.csv", PairRecord, pairs)
        atomic_write_text(self.root / "dataset.json", json.dumps(asdict(info), indent=2, default=str) + "\n")


class PairDataset:
    """Read access to a pair dataset. Opening checks ``dataset.json`` and parses both CSV files;
    :func:`validate` checks every file."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        meta = self.root / "dataset.json"
        if not meta.is_file():
            raise DatasetError(f"{meta}: not found (not a pair dataset, or its writer did not finish)")
        try:
            d = json.loads(meta.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{meta}: invalid JSON ({e})") from None
        check_info(d, meta)
        known = {f.name for f in fields(DatasetInfo)}
        self.info = DatasetInfo(**{k: v for k, v in d.items() if k in known})
        self.images: dict[str, ImageRecord] = {}
        for i, row in enumerate(self._rows("images.csv"), start=2):
            rec = _parse_row(ImageRecord, row, f"{self.root / 'images.csv'} line {i}")
            self.images[rec.id] = rec
        self.pairs: list[PairRecord] = [
            _parse_row(PairRecord, row, f"{self.root / 'pairs.csv'} line {i}")
            for i, row in enumerate(self._rows("pairs.csv"), start=2)
        ]

    def _rows(self, name: str) -> Iterator[dict]:
        path = self.root / name
        if not path.is_file():
            raise DatasetError(f"{path}: not found")
        with open(path, newline="") as f:
            yield from csv.DictReader(f)

    @property
    def name(self) -> str:
        return self.info.name

    def split(self, split: str) -> list[PairRecord]:
        return [p for p in self.pairs if p.split == split]

    def image_path(self, image_id: str) -> Path:
        return self.root / "images" / f"{image_id}.png"

    def image(self, image_id: str) -> np.ndarray:
        """(H, W) float32 in [0, 1]."""
        return read_image(self.image_path(image_id)).astype(np.float32) / 255.0

    def has_geometry(self, image_id: str) -> bool:
        return (self.root / "geometry" / f"{image_id}.npz").is_file()

    def geometry(self, image_id: str) -> dict[str, np.ndarray] | None:
        path = self.root / "geometry" / f"{image_id}.npz"
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except Exception as e:  # zipfile / pickle errors: name the file
            raise DatasetError(f"{path}: unreadable geometry ({e})") from None

    def flow(self, pair: PairRecord) -> np.ndarray:
        """(H1, W1, 2) float32, NaN where a pixel of image 1 has no correspondence."""
        path = self._safe_path(pair.flow)
        try:
            with np.load(path) as z:
                flow = z["flow"]
        except FileNotFoundError:
            raise DatasetError(f"{path}: flow file not found") from None
        except Exception as e:
            raise DatasetError(f"{path}: unreadable flow ({e})") from None
        rec = self.images[pair.image1]
        if flow.shape != (rec.height, rec.width, 2):
            raise DatasetError(f"{path}: flow has shape {flow.shape}, image {pair.image1} is "
                               f"{rec.height}x{rec.width} so expected ({rec.height}, {rec.width}, 2)")
        return flow.astype(np.float32)

    def _safe_path(self, rel: str) -> Path:
        p = (self.root / rel).resolve()
        if not p.is_relative_to(self.root.resolve()):
            raise DatasetError(f"{self.root / 'pairs.csv'}: flow path {rel!r} escapes the dataset root")
        return p


def validate(root: str | Path, check_files: bool = True) -> list[str]:
    """Every problem found in the dataset at ``root``, each naming its file; empty when valid."""
    root = Path(root)
    try:
        ds = PairDataset(root)
    except DatasetError as e:
        return [str(e)]
    problems: list[str] = []
    if ds.info.num_images != len(ds.images):
        problems.append(f"{root / 'dataset.json'}: num_images {ds.info.num_images} but images.csv has {len(ds.images)}")
    if ds.info.num_pairs != len(ds.pairs):
        problems.append(f"{root / 'dataset.json'}: num_pairs {ds.info.num_pairs} but pairs.csv has {len(ds.pairs)}")
    for rec in ds.images.values():
        where = f"{root / 'images.csv'} image {rec.id}"
        intr = (rec.fx, rec.fy, rec.cx, rec.cy)
        if not all(math.isfinite(v) for v in intr):
            problems.append(f"{where}: non-finite intrinsics {intr}")
        if rec.has_pose and abs(np.linalg.norm([rec.qw, rec.qx, rec.qy, rec.qz]) - 1) > 1e-4:
            problems.append(f"{where}: quaternion is not unit length")
        if not check_files:
            continue
        ip = ds.image_path(rec.id)
        if not ip.is_file():
            problems.append(f"{ip}: missing image")
            continue
        try:
            img = read_image(ip)
        except OSError as e:
            problems.append(str(e))
            continue
        if img.dtype != np.uint8:
            problems.append(f"{ip}: expected 8-bit grayscale, got {img.dtype}")
        if img.shape != (rec.height, rec.width):
            problems.append(f"{ip}: size {img.shape[1]}x{img.shape[0]} but images.csv says {rec.width}x{rec.height}")
        gp = root / "geometry" / f"{rec.id}.npz"
        if gp.is_file():
            try:
                g = ds.geometry(rec.id)
                if g["xyz"].shape != (rec.height, rec.width, 3):
                    problems.append(f"{gp}: xyz has shape {g['xyz'].shape}, expected ({rec.height}, {rec.width}, 3)")
                for k in ("depth", "shadow"):
                    if k in g and g[k].shape != (rec.height, rec.width):
                        problems.append(f"{gp}: {k} has shape {g[k].shape}, expected ({rec.height}, {rec.width})")
            except (DatasetError, KeyError) as e:
                problems.append(f"{gp}: {e}")
    seen = set()
    for i, p in enumerate(ds.pairs, start=2):
        where = f"{root / 'pairs.csv'} line {i}"
        for im in (p.image1, p.image2):
            if im not in ds.images:
                problems.append(f"{where}: image {im!r} is not in images.csv")
        if p.split not in SPLITS:
            problems.append(f"{where}: split {p.split!r} is not one of {SPLITS}")
        if (p.image1, p.image2) in seen:
            problems.append(f"{where}: duplicate pair {p.image1}, {p.image2}")
        seen.add((p.image1, p.image2))
        try:
            fp = ds._safe_path(p.flow)
        except DatasetError as e:
            problems.append(f"{where}: {e}")
            continue
        if not check_files or p.image1 not in ds.images or p.image2 not in ds.images:
            continue
        if not fp.is_file():
            problems.append(f"{fp}: missing flow for pair {p.name}")
            continue
        try:
            flow = ds.flow(p)
        except DatasetError as e:
            problems.append(str(e))
            continue
        r2 = ds.images[p.image2]
        ok = np.isfinite(flow).all(axis=2)
        n = int(ok.sum())
        if n != p.n_corr:
            problems.append(f"{fp}: {n} pixels have a correspondence but pairs.csv says n_corr={p.n_corr}")
        if n:
            f = flow[ok]
            if (f[:, 0] < -0.5).any() or (f[:, 0] > r2.width - 0.5).any() or (f[:, 1] < -0.5).any() or (f[:, 1] > r2.height - 0.5).any():
                problems.append(f"{fp}: flow points outside image {p.image2} ({r2.width}x{r2.height})")
    return problems


def summary(root: str | Path) -> dict:
    """Counts and statistics of a dataset for ``astrofeat dataset info``."""
    ds = PairDataset(root)
    by_split = {s: len(ds.split(s)) for s in SPLITS}
    views = np.array([p.view_change_deg for p in ds.pairs]) if ds.pairs else np.zeros(0)
    corr = np.array([p.n_corr for p in ds.pairs]) if ds.pairs else np.zeros(0)
    bodies = sorted({r.body for r in ds.images.values()})
    return {
        "root": str(ds.root), "name": ds.name, "creator": ds.info.creator, "seed": ds.info.seed,
        "images": len(ds.images), "pairs": len(ds.pairs), "splits": by_split, "bodies": bodies,
        "with_geometry": sum(ds.has_geometry(i) for i in ds.images),
        "view_change_deg": [float(np.min(views)), float(np.median(views)), float(np.max(views))] if len(views) else None,
        "correspondences_median": float(np.median(corr)) if len(corr) else None,
        "cameras": ds.info.cameras,
    }
