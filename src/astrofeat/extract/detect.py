"""Sparse features from dense network maps (sec. III-D): NMS, threshold, top-N, descriptor sampling,
multi-scale image pyramid.

The functions here take plain arrays (numpy, or anything ``np.asarray`` accepts, torch tensors on
the CPU included), so the torch path (:class:`DenseExtractor`) and the ONNX Runtime path share one
post-processing: an ONNX extractor subclasses :class:`DenseExtractor` and overrides
:meth:`DenseExtractor.dense_maps`.

Dense maps of one image (DESIGN.md, "Dense network output"), batch dimension dropped:
``det (H, W)`` and ``qlt (H, W)`` in [0, 1], ``des (D, H/s, W/s)`` at the network stride ``s``.
"""
from __future__ import annotations

import json
import math
import threading
from dataclasses import asdict, dataclass, is_dataclass

import numpy as np

from astrofeat.extract.config import DetectConfig
from astrofeat.extract.sampling import bilinear_cells, interpolate_corners, sample_descriptors  # noqa: F401 (re-exported)
from astrofeat.features import Features, as_float_image


def feature_budget(width: int, height: int, density: float = 0.001, max_features: int | None = None) -> int:
    """N = round(density * h * w) (sec. III-D), capped by ``max_features``; at least 1."""
    n = max(1, int(round(density * width * height)))
    return min(n, max_features) if max_features else n


@dataclass(frozen=True)
class Level:
    """One pyramid level: the input image resized to ``width`` x ``height``.

    ``scale`` is the Features convention (1 = full resolution, 2 = an image half the size).
    """

    width: int
    height: int
    sx: float  # input pixels per level pixel, horizontally
    sy: float

    @property
    def scale(self) -> float:
        return math.sqrt(self.sx * self.sy)

    def to_input(self, xy: np.ndarray) -> np.ndarray:
        """Level pixel coordinates (n, 2) -> input-image coordinates, pixel-centre convention."""
        xy = np.asarray(xy, np.float64)
        return np.stack([(xy[:, 0] + 0.5) * self.sx - 0.5, (xy[:, 1] + 0.5) * self.sy - 0.5], axis=1)


_KERNEL3 = np.ones((3, 3), np.uint8)  # 3x3 neighbourhood of the NMS
_NMS_BUFFERS = threading.local()  # per thread: the NMS's work maps of the last map size


def _nms_buffers(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Work maps of :func:`nms_candidates` (smoothed f64, tie term f32, dilated f64, peaks u8), kept between
    calls: fresh 2 MB maps at 512^2 cost page faults on every image (~1 ms of the ~2.5 ms the filters take)."""
    held = getattr(_NMS_BUFFERS, "maps", None)
    if held is None or held[0].shape != shape:
        held = (np.empty(shape, np.float64), np.empty(shape, np.float32), np.empty(shape, np.float64),
                np.empty(shape, np.uint8))
        _NMS_BUFFERS.maps = held
    return held


def _round_to(v: float, multiple: int) -> int:
    return max(multiple, int(round(v / multiple)) * multiple)


def pyramid_levels(width: int, height: int, cfg: DetectConfig, size_multiple: int = 1) -> list[Level]:
    """Image pyramid with ``cfg.levels_per_octave`` levels per octave (scale factor k = 2^(1/4)).

    Level i has relative size ``max_scale * k^-i``; levels whose longer side exceeds ``max_size`` are
    skipped, the pyramid stops before the shorter side drops below ``min_size``, and each side is
    rounded to ``size_multiple`` (the network's input granularity). With ``cfg.pyramid`` off, or when
    no level fits, the single level at ``max_scale`` is used.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"pyramid_levels: image size must be positive, got {width}x{height}")
    if cfg.levels_per_octave < 1:
        raise ValueError(f"detect.levels_per_octave must be >= 1, got {cfg.levels_per_octave}")
    k = 2.0 ** (1.0 / cfg.levels_per_octave)

    def level(rel: float) -> Level:
        w, h = _round_to(width * rel, size_multiple), _round_to(height * rel, size_multiple)
        return Level(w, h, width / w, height / h)

    if not cfg.pyramid:
        return [level(cfg.max_scale)]
    levels: list[Level] = []
    for i in range(64):
        rel = cfg.max_scale * k ** (-i)
        if min(width, height) * rel < cfg.min_size - 1e-9:
            break
        if max(width, height) * rel > cfg.max_size + 1e-9:
            continue
        lv = level(rel)
        if not levels or (lv.width, lv.height) != (levels[-1].width, levels[-1].height):
            levels.append(lv)
    return levels or [level(cfg.max_scale)]


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float32 resized to (height, width); area averaging when shrinking (anti-aliasing)."""
    import cv2

    h, w = image.shape
    if (w, h) == (width, height):
        return np.ascontiguousarray(image, np.float32)
    interp = cv2.INTER_AREA if width < w and height < h else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(image, np.float32), (width, height), interpolation=interp)


def nms_candidates(det: np.ndarray, qlt: np.ndarray, threshold: float = 0.5, border: int = 16,
                   max_candidates: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of the detection map (sec. III-D).

    det, qlt: (H, W) in [0, 1] (repeatability and reliability for R2D2-style networks; qlt all ones
    where a network has none). The map is smoothed with a 3x3 box filter (removing the highest
    spatial frequencies) and every pixel equal to the maximum of its 3x3 neighbourhood is a candidate
    (ties: larger raw detection, then first in raster order); candidates whose raw detection output is below
    ``threshold`` or that lie within ``border`` pixels of the edge are dropped; the rest are ranked by
    the combined score det * qlt (highest first, ties by raster order).

    Returns ``xy (n, 2) int64`` level pixel coordinates and ``scores (n,) float32``.
    """
    import cv2

    det = np.ascontiguousarray(det, np.float32)
    qlt = np.asarray(qlt, np.float32)
    if det.ndim != 2 or qlt.shape != det.shape:
        raise ValueError(f"nms_candidates: det and qlt must be (H, W) of one size, got {det.shape}, {qlt.shape}")
    h, w = det.shape
    b = min(max(border, 0), h, w)
    if h <= 2 * b or w <= 2 * b:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    # candidates lie in [b, h - b) x [b, w - b); whether one is a maximum and whether a neighbour is a tied
    # maximum before it reads det up to 3 pixels further out, so with b >= 3 the filters run on that
    # region only (offset o; its outermost rows and columns come out wrong and are never read)
    o = b - 3 if b >= 3 else 0
    region = det[o:h - o, o:w - o]
    hr, wr = region.shape
    # OpenCV's 3x3 box filter and maximum, borders replicated (scipy's mode="nearest"), in float64: the box
    # filter sums before it divides, so a saturated flat region (det = 1) stays exactly flat. Ties of the
    # smoothed map (a single-pixel peak smooths into a 3x3 plateau) go to the larger raw detection (the
    # 1e-7 det term)
    smooth, tie, dilated, peaks = _nms_buffers(region.shape)
    cv2.boxFilter(region, cv2.CV_64F, (3, 3), dst=smooth, borderType=cv2.BORDER_REPLICATE)  # sums in float64
    np.add(smooth, np.multiply(region, np.float32(1e-7), out=tie), out=smooth)
    cv2.dilate(smooth, _KERNEL3, dst=dilated, borderType=cv2.BORDER_REPLICATE)
    cv2.compare(smooth, dilated, cv2.CMP_EQ, dst=peaks)
    found = cv2.findNonZero(peaks[b - o:h - b - o, b - o:w - b - o])  # x, y in raster order
    if found is None:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    found = found.reshape(-1, 2).astype(np.int64)
    xs, ys = found[:, 0] + b, found[:, 1] + b
    # the rest is per candidate (a few thousand of 512^2 pixels): the raw threshold, the score, and the
    # plateau rule (a saturated map would make every pixel a maximum): of tied maxima keep only those
    # without a tied maximum before them in raster order (left, upper left, above, upper right)
    flat = ys * w + xs
    raw = det.ravel()[flat]
    keep = raw >= threshold
    if not keep.all():
        xs, ys, flat, raw = xs[keep], ys[keep], flat[keep], raw[keep]
    scores = raw * qlt[ys, xs]  # not qlt.ravel(): that would copy a broadcast view of ones
    local = (ys - o) * wr + (xs - o)  # index into the region's maps
    sm, pk = smooth.ravel(), peaks.ravel()

    def untied(idx: np.ndarray) -> np.ndarray:
        x, y, at = xs[idx], ys[idx], local[idx]
        own, free = sm[at], np.ones(len(idx), bool)
        for dy, dx in ((-1, -1), (-1, 0), (-1, 1), (0, -1)):
            ok = (y + dy >= 0) & (x + dx >= 0) & (x + dx < w)
            q = np.where(ok, at + dy * wr + dx, 0)
            free &= ~(ok & (pk[q] != 0) & (sm[q] == own))
        return idx[free]

    every = np.arange(len(scores))
    if max_candidates is not None and 0 < max_candidates < len(scores):
        # only candidates scoring at least the max_candidates-th best can be in the top (ties at that score
        # stay in raster order, so the stable sort of those gives the full sort's first entries); the
        # plateau rule runs on those alone unless it leaves fewer than max_candidates
        kth = np.partition(scores, len(scores) - max_candidates)[len(scores) - max_candidates]
        top = untied(np.flatnonzero(scores >= kth))
        if len(top) < max_candidates:
            top = untied(every)
    else:
        top = untied(every)
    order = top[np.argsort(-scores[top], kind="stable")][:max_candidates]
    return np.stack([xs[order], ys[order]], axis=1), scores[order].astype(np.float32)


def _check_maps(maps: dict, level: Level, stride: int, need_des: bool = True
                ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    missing = ({"des", "det", "qlt"} if need_des else {"det", "qlt"}) - set(maps)
    if missing:
        raise ValueError(f"dense_maps returned no {sorted(missing)}")
    det, qlt = (np.asarray(maps[k], np.float32) for k in ("det", "qlt"))
    det, qlt = det.reshape(det.shape[-2:]), qlt.reshape(qlt.shape[-2:])
    want = (level.height, level.width)
    if det.shape != want or qlt.shape != want:
        raise ValueError(f"dense maps: det {det.shape} / qlt {qlt.shape} do not match the input {want}")
    if not need_des:
        return None, det, qlt
    des = np.asarray(maps["des"], np.float32)
    des = des.reshape(des.shape[-3:])
    if des.shape[1:] != (level.height // stride, level.width // stride):
        raise ValueError(f"dense maps: des {des.shape} does not match input {want} at stride {stride}")
    return des, det, qlt


def sparse_from_levels(maps_per_level: list[dict], levels: list[Level], stride: int, n: int,
                       cfg: DetectConfig, image_size: tuple[int, int], describe=None) -> Features:
    """Top-``n`` features over every level's NMS candidates, mapped to input-image coordinates.

    Each feature keeps the scale of its level (``Features.scales``); descriptors are sampled at the
    feature's level pixel from that level's map, or, with ``describe(level_index, xy) -> (n, D)``,
    computed by it (the maps then need no ``des``).
    """
    cand_xy, cand_sc, cand_lv = [], [], []
    checked = []
    for li, (maps, lv) in enumerate(zip(maps_per_level, levels)):
        des, det, qlt = _check_maps(maps, lv, stride, need_des=describe is None)
        checked.append(des)
        xy, sc = nms_candidates(det, qlt, cfg.detection_threshold, cfg.border, max_candidates=n)
        cand_xy.append(xy)
        cand_sc.append(sc)
        cand_lv.append(np.full(len(xy), li))
    if len(levels) == 1:
        xy, sc, lv = cand_xy[0][:n], cand_sc[0][:n], cand_lv[0][:n]
    else:
        xy = np.concatenate(cand_xy) if cand_xy else np.zeros((0, 2), np.int64)
        sc = np.concatenate(cand_sc) if cand_sc else np.zeros(0, np.float32)
        lv = np.concatenate(cand_lv) if cand_lv else np.zeros(0, np.int64)
        keep = np.argsort(-sc, kind="stable")[:n]
        xy, sc, lv = xy[keep], sc[keep], lv[keep]
    kp = np.zeros((len(xy), 2))
    scales = np.zeros(len(xy), np.float32)
    parts = {}
    for li, level in enumerate(levels):
        sel = lv == li
        if sel.any():
            kp[sel] = level.to_input(xy[sel])
            parts[li] = (sel, describe(li, xy[sel]) if describe is not None
                         else sample_descriptors(checked[li], xy[sel], stride))
            scales[sel] = level.scale
    if parts:
        dim = next(iter(parts.values()))[1].shape[1]
    elif describe is not None:
        dim = describe(0, np.zeros((0, 2), np.int64)).shape[1]
    else:
        dim = checked[0].shape[0] if checked else 0
    desc = np.zeros((len(xy), dim), np.float32)
    for sel, d in parts.values():
        desc[sel] = d
    return Features(kp, scales, sc, desc, image_size, {"metric": "l2", "levels": len(levels)})


class DenseExtractor:
    """:class:`~astrofeat.features.Extractor` for any network with the dense-output contract.

    ``model``: a torch ``nn.Module`` with ``forward(x (B, 1, H, W)) -> {des (B, D, H/s, W/s),
    det (B, 1, H, W), qlt (B, 1, H, W)}`` and attributes ``stride`` (s) and ``size_multiple``. Other
    back ends (ONNX Runtime) subclass this, pass ``model=None`` with ``stride``/``size_multiple``/
    ``fingerprint``, and override :meth:`dense_maps`.
    """

    def __init__(self, model=None, config: DetectConfig | None = None, name: str | None = None,
                 stride: int | None = None, size_multiple: int | None = None, fingerprint: str | None = None):
        self.model = model
        self.cfg = config or DetectConfig()
        self.stride = int(stride or getattr(model, "stride", 1))
        self.size_multiple = int(size_multiple or getattr(model, "size_multiple", self.stride))
        if self.stride < 1 or self.size_multiple < 1 or self.size_multiple % self.stride:
            raise ValueError(f"DenseExtractor: size_multiple {self.size_multiple} must be a positive multiple "
                             f"of stride {self.stride}")
        self.name = name or getattr(model, "arch_name", "") or getattr(model, "name", None) or type(model).__name__
        self._fingerprint = fingerprint
        if model is not None:
            model.eval()

    @property
    def multiscale(self) -> bool:
        return self.cfg.pyramid

    def config(self) -> dict:
        if self._fingerprint is None:
            from astrofeat.models.registry import weights_fingerprint

            self._fingerprint = weights_fingerprint(self.model) if self.model is not None else ""
        cfg = {"type": "dense", "name": self.name, "model": type(self.model).__name__,
               "weights_sha256": self._fingerprint, "stride": self.stride, "size_multiple": self.size_multiple,
               "multiscale": self.multiscale, "descriptor_metric": "l2", "detect": asdict(self.cfg)}
        arch = getattr(self.model, "config", None)
        if is_dataclass(arch):  # settings without weights (LAFE's desc_blur) change the features too
            cfg["model_config"] = asdict(arch)
        return cfg

    def dense_maps(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Network maps of one (H, W) float32 image whose sides are multiples of ``size_multiple``:
        ``des (D, H/s, W/s)``, ``det (H, W)``, ``qlt (H, W)`` as numpy arrays."""
        import torch

        with torch.inference_mode():
            out = self.model(torch.from_numpy(np.ascontiguousarray(image, np.float32))[None, None].to(self._device()))
        return {k: out[k][0].float().cpu().numpy() for k in ("des", "det", "qlt")}

    @property
    def sparse(self) -> bool:
        """Whether descriptors are computed at the keypoints (:meth:`detection_maps` + :meth:`describe`) instead
        of sampled from a dense map: a model that declares ``sparse_descriptors`` (LAFE's stride-4 decoder,
        extract/fine.py)."""
        return bool(getattr(self.model, "sparse_descriptors", False))

    def detection_maps(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """``det (H, W)``, ``qlt (H, W)`` and what :meth:`describe` reads (needs :attr:`sparse`): the decoder's
        ``coarse (H/8, W/8, D)`` and ``hidden (H/4, W/4, E)``, channels-last."""
        import torch

        x = torch.from_numpy(np.ascontiguousarray(image, np.float32))[None, None]
        with torch.inference_mode():
            out = self.model(x.to(self._device()), sparse=True)
        maps = {k: out[k][0, 0].float().cpu().numpy() for k in ("det", "qlt")}
        for k in ("coarse", "hidden"):
            maps[k] = np.ascontiguousarray(out[k][0].float().permute(1, 2, 0).cpu().numpy())
        return maps

    def describe(self, maps: dict[str, np.ndarray], xy: np.ndarray) -> np.ndarray:
        """Descriptors ``(n, D)`` at level pixels ``xy (n, 2)`` from :meth:`detection_maps`' ``maps``."""
        from astrofeat.extract.fine import fine_descriptors

        weight, bias = (v.float().cpu().numpy() for v in self.model.descriptor_residual())
        return fine_descriptors(maps["coarse"], maps["hidden"], weight, bias, 1e-12, xy)  # F.normalize's eps

    def _device(self):
        import torch

        try:
            return next(self.model.parameters()).device
        except StopIteration:
            return torch.device("cpu")

    def levels(self, width: int, height: int) -> list[Level]:
        return pyramid_levels(width, height, self.cfg, self.size_multiple)

    def extract(self, image: np.ndarray) -> Features:
        """Features of an (H, W) grayscale image: top N = round(0.001 h w) over all pyramid levels; when
        :attr:`sparse`, the descriptors are computed at the chosen keypoints only."""
        img = as_float_image(image)
        h, w = img.shape
        n = feature_budget(w, h, self.cfg.density, self.cfg.max_features)
        levels = self.levels(w, h)
        if not self.sparse:
            maps = [self.dense_maps(resize_image(img, lv.width, lv.height)) for lv in levels]
            return sparse_from_levels(maps, levels, self.stride, n, self.cfg, (w, h))
        maps = [self.detection_maps(resize_image(img, lv.width, lv.height)) for lv in levels]
        return sparse_from_levels(maps, levels, self.stride, n, self.cfg, (w, h),
                                  describe=lambda li, xy: self.describe(maps[li], xy))

    def detection_map(self, image: np.ndarray) -> np.ndarray:
        """det * qlt at full resolution (single scale), for figures (Fig. 9)."""
        img = as_float_image(image)
        h, w = img.shape
        lv = pyramid_levels(w, h, DetectConfig(**{**asdict(self.cfg), "pyramid": False, "max_scale": 1.0}),
                            self.size_multiple)[0]
        m = self.dense_maps(resize_image(img, lv.width, lv.height))
        score = np.asarray(m["det"], np.float32).reshape(lv.height, lv.width) * \
            np.asarray(m["qlt"], np.float32).reshape(lv.height, lv.width)
        return resize_image(score, w, h)

    def __repr__(self) -> str:
        return f"DenseExtractor({self.name!r}, {json.dumps(asdict(self.cfg))})"
