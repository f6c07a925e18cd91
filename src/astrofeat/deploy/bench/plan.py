"""``astrofeat bench``, before any measurement: its settings (:class:`BenchConfig`), the input images and
every ``--methods`` entry resolved to a file a worker process can load (:func:`prepare_methods`)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

STAGES = ("load", "resize", "inference", "sparse", "save")
BACKENDS = ("torch", "onnx", "int8")
# compared methods sit next to each other, so each run measures them minutes apart at most; the pretrained
# peers (XFeat, DISK) come with their learned matchers (LighterGlue, LightGlue), timed per image pair
DEFAULT_METHODS = ("lafe:onnx", "rootsift", "lafe:int8", "xfeat+lightglue", "disk-orig+lightglue", "lafe:torch",
                   "hafe-r2d2:torch")


@dataclass
class BenchConfig:
    size: int = 512  # network input side (single scale)
    threads: tuple = (1, "all")
    methods: tuple = DEFAULT_METHODS
    images: str | None = None  # image source (dataset, folder, list, glob); None: Moon-texture tiles
    count: int = 8  # images per measurement (the first is the warm-up)
    source_size: int = 1024  # side of the generated tiles on disk (the paper resized 1024^2 frames)
    frame_format: str = "pgm"  # generated tiles: "pgm" (uncompressed, as a camera delivers a frame) or "png"
    repeats: int = 5
    time_limit_s: float = 30.0  # per measurement: stop after this much timed work (at least 2 images)
    threshold: float = 0.0
    density: float = 0.001
    exporter: str = "dynamo"
    calibration_images: int = 16
    worker_timeout_s: float = 1800.0
    seed: int = 0


@dataclass
class Method:
    """A resolved ``--methods`` entry: ``kind`` in torch, onnx, baseline; ``path`` the file a worker loads."""

    label: str
    kind: str
    path: str
    family: str  # lafe, hafe-r2d2, rootsift, ... (for the comparisons)
    precision: str = "fp32"
    weights: str = ""
    matcher: str = ""  # "lightglue": its learned matcher is timed per image pair too


def thread_counts(spec) -> list[int]:
    """``"1,all"`` or (1, "all") -> [1, cores]; duplicates dropped, order kept."""
    from astrofeat.extract.onnx_runtime import all_threads

    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[int] = []
    for item in items:
        text = str(item).strip().lower()
        if text == "all":
            n = all_threads()
        else:
            try:
                n = int(text)
            except ValueError:
                raise ValueError(f"--threads: expected numbers or 'all', got {item!r}") from None
            if n < 1:
                raise ValueError(f"--threads: thread counts must be positive, got {n}")
        if n not in out:
            out.append(n)
    return out


FRAME_FORMATS = ("pgm", "png")


def make_tiles(folder: Path, count: int, side: int, seed: int = 0, frame_format: str = "pgm") -> list[Path]:
    """``count`` grayscale tiles ``side`` x ``side`` cut from the bundled Moon texture (random crops, flips
    and sensor-like noise), standing in for camera frames when no images are given. ``frame_format``:
    ``"pgm"`` (8-bit binary PGM: the raw pixels behind a short header, as a camera or a PDS ``.IMG``
    delivers a frame; reading one is a copy) or ``"png"`` (zlib-compressed: the ``load`` stage then
    measures a PNG decoder, ~8 ms for 1024^2 here)."""
    import cv2

    from astrofeat.io import atomic_write_bytes, read_image, write_png

    if frame_format not in FRAME_FORMATS:
        raise ValueError(f"frame format must be one of {FRAME_FORMATS}, got {frame_format!r}")

    moon = read_image(Path(__file__).resolve().parents[2] / "resources" / "moon.png").astype(np.float32)
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    h, w = moon.shape
    for i in range(count):
        c = int(rng.integers(min(h, w) * 3 // 4, min(h, w) + 1))
        y, x = int(rng.integers(0, h - c + 1)), int(rng.integers(0, w - c + 1))
        tile = cv2.resize(moon[y:y + c, x:x + c], (side, side), interpolation=cv2.INTER_CUBIC)
        if rng.random() < 0.5:
            tile = tile[:, ::-1]
        tile = tile + rng.normal(0.0, 2.0, tile.shape)
        tile = np.clip(np.rint(tile), 0, 255).astype(np.uint8)
        if frame_format == "png":
            paths.append(write_png(folder / f"tile_{i:03d}.png", tile))
        else:
            header = f"P5\n{side} {side}\n255\n".encode("ascii")  # netpbm binary graymap
            paths.append(atomic_write_bytes(folder / f"tile_{i:03d}.pgm", header + tile.tobytes()))
    return paths


def bench_images(cfg: BenchConfig, work: Path) -> list[Path]:
    if cfg.images is None:
        return make_tiles(work / "images", cfg.count, cfg.source_size, cfg.seed, cfg.frame_format)
    from astrofeat.deploy.inputs import image_source
    from astrofeat.deploy.quantize import pick

    items = image_source(cfg.images, splits=("test", "val", "train"))
    return [im.path for im in pick(items, cfg.count, cfg.seed)]


def _family(name: str) -> str:
    return Path(name).name.lower()


def prepare_methods(cfg: BenchConfig, work: Path, images: list[Path], echo=print) -> list[Method]:
    """Resolve every ``--methods`` entry to a file a worker can load: checkpoints for torch (a random
    network is saved once so torch and ONNX time the same weights), exported ONNX files, the pretrained
    peers by name; ``+lightglue`` adds the learned matcher for the method's descriptors."""
    from astrofeat.extract.methods import split_matcher

    methods: list[Method] = []
    networks: dict[str, tuple[str, str, str]] = {}  # spec -> (checkpoint dir, weights note, family)
    onnx_files: dict[tuple[str, str], str] = {}
    for entry in cfg.methods:
        spec, matcher = split_matcher(str(entry).strip())
        if matcher not in (None, "lightglue"):
            raise ValueError(f"--methods {entry}: only +lightglue is timed as a matcher")
        m = _resolve(spec, cfg, work, images, networks, onnx_files, echo)
        if matcher:
            m.matcher = matcher
            m.label += " + " + ("LighterGlue" if m.family == "xfeat" else "LightGlue")
        methods.append(m)
    return methods


def _resolve(spec: str, cfg: BenchConfig, work: Path, images: list[Path], networks: dict, onnx_files: dict,
             echo) -> Method:
    from astrofeat.extract.opencv import BASELINES
    from astrofeat.models.peers import PEER_NAMES, PeerUnavailable, weight_file

    low = spec.lower()
    if low in PEER_NAMES:  # pretrained peers: XFeat (its own detection), DISK (the dense contract, torch)
        try:
            weight_file(low)
        except PeerUnavailable as e:
            raise ValueError(f"--methods {spec}: {e}") from None
        return Method({"xfeat": "XFeat", "disk-orig": "DISK"}.get(low, low), "peer", low, low,
                      weights=f"pretrained ({low})")
    if low in BASELINES:
        return Method(low if low != "rootsift" else "RootSIFT", "baseline", low, low)
    if low.endswith(".onnx"):
        if not Path(spec).is_file():
            raise ValueError(f"--methods {spec}: ONNX file not found")
        return Method(Path(spec).stem + " (onnx)", "onnx", spec, _family(Path(spec).stem), weights=spec)
    name, _, backend = spec.rpartition(":")
    if not name or backend not in BACKENDS:
        name, backend = spec, "torch"
    if name not in networks:
        networks[name] = _network_checkpoint(name, work, echo)
    ckpt, weights, family = networks[name]
    if backend == "torch":
        return Method(f"{family} torch", "torch", ckpt, family, weights=weights)
    key = (name, backend)
    if key not in onnx_files:
        # one file per network: two networks of one family (the shipped lafe and a checkpoint) must not share it
        same = [n for n, v in networks.items() if v[2] == family]
        stem = family if same.index(name) == 0 else f"{family}{same.index(name) + 1}"
        onnx_files[key] = _export(ckpt, work / f"{stem}-{backend}.onnx", backend, cfg, images, echo)
    return Method(f"{family} ONNX {'int8' if backend == 'int8' else 'fp32'}", "onnx", onnx_files[key],
                  family, "int8" if backend == "int8" else "fp32", weights)


def _network_checkpoint(name: str, work: Path, echo) -> tuple[str, str, str]:
    import torch

    from astrofeat.models.registry import (ARCHITECTURES, META_FILE, build, load_checkpoint, save_checkpoint,
                                           shipped_path)

    if Path(name).exists():
        model = load_checkpoint(name)
        return str(Path(name)), f"checkpoint {name}", getattr(model, "arch_name", "") or _family(name)
    if name not in ARCHITECTURES:
        raise ValueError(f"--methods {name}: neither a network ({', '.join(ARCHITECTURES)}), a checkpoint, "
                         f"an .onnx file nor a baseline")
    shipped = shipped_path(name)
    if (shipped / META_FILE).is_file():
        return str(shipped), f"shipped {name}", name
    echo(f"bench: no shipped weights for {name}: timing a randomly initialised {name} (same cost)")
    torch.manual_seed(0)
    path = save_checkpoint(build(name), work / "checkpoints" / name,
                           {"notes": "random initialisation for astrofeat bench (timing only)"})
    return str(path), "random init (untrained)", name


def _export_is_current(path: Path, ckpt: str, exporter: str) -> bool:
    """Whether ``path`` (left by an earlier bench in this folder) was exported from these weights."""
    if not path.is_file():
        return False
    import onnx

    from astrofeat.extract.onnx_graph import META_PREFIX
    from astrofeat.models.registry import read_checkpoint_meta

    meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    return (meta.get(META_PREFIX + "weights_sha256") == read_checkpoint_meta(ckpt).get("weights_sha256")
            and meta.get(META_PREFIX + "exporter") == exporter)


def _export(ckpt: str, out: Path, backend: str, cfg: BenchConfig, images: list[Path], echo) -> str:
    """fp32 export of checkpoint ``ckpt``; for int8, quantisation of that fp32 file (exported once)."""
    from astrofeat.deploy.export import export_model, quantize_onnx

    fp32 = out.with_name(out.name.replace("-int8.onnx", "-onnx.onnx"))
    if not _export_is_current(fp32, ckpt, cfg.exporter):
        echo(f"bench: exporting {ckpt} to {fp32.name} ({cfg.exporter} exporter)")
        export_model(ckpt, fp32, exporter=cfg.exporter)
    if backend == "int8":
        from astrofeat.io import file_sha256

        listing = out.with_suffix(".calibration.txt")
        stamp = out.with_suffix(".source.txt")  # what the int8 file in this folder was quantised from
        source = (f"{file_sha256(fp32)} {cfg.calibration_images} {cfg.size}\n"
                  + "".join(f"{p.resolve()}\n" for p in images))
        if out.is_file() and stamp.is_file() and stamp.read_text() == source:
            return str(out)
        echo(f"bench: quantising {fp32.name} to {out.name} (int8, calibrated on {cfg.calibration_images} bench images)")
        listing.write_text("".join(f"{p.resolve()}\n" for p in images))
        quantize_onnx(fp32, out, listing, calibration_images=cfg.calibration_images, calibration_size=cfg.size)
        stamp.write_text(source)
        return str(out)
    return str(fp32)
