"""Training-data augmentation of sec. III-C (the random homography of eq. 14 is in
:mod:`astrofeat.dataset.homography`).

Paired pipeline (HAFE), :class:`PairAugmenter`:

1. image 1: random scaling so that its shortest edge is ``min_edge``–``max_edge`` px (256–1024);
2. image 2: the true relative scale is measured from the correspondences (those of crop 1, whose
   position depends on step 1 only and is drawn first) and image 2 is scaled so
   that the remaining scale difference is ``k_rnd`` with ``ln k_rnd ~ U(-ln k / 2, ln k / 2)``,
   ``k = 2^(1/4)`` (the pyramid factor used at inference);
3. image 1: random crop, each position weighted by the correspondences inside it;
4. image 2: the crop holding most of crop 1's correspondences (deterministic);
5. both: joint random horizontal flip;
6. both: uniform pixel noise ``U(-lambda_n, lambda_n)``;
7. image 2: gain ``g`` with ``ln g ~ U(-ln lambda_g, ln lambda_g)``.

Single-image pipeline (LAFE), :class:`SingleImageAugmenter`: ``H_rnd`` warp, scaling, random crop,
flip, uniform noise, random gain; the student's copy then gets its own gain (``lambda_g^st``) and
Gaussian noise (``lambda_sigma^st``).

Geometry conventions (docs/conventions.md): pixel centres at integer coordinates. Every geometric
step is a 3x3 matrix on pixel coordinates; a pipeline composes them into one map per image
(``A1``: original image 1 -> crop 1, ``A2``: original image 2 -> crop 2), resamples each image once
and the flow once, so the flow stays exact: ``aflow(p) = A2 flow(A1^-1 p)`` with the flow sampled
bilinearly where all contributing pixels have a correspondence. ``aflow`` is ``(c, c, 2)`` float32
in crop-2 pixel coordinates, NaN where crop 1's pixel has no correspondence inside crop 2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from astrofeat.dataset.homography import (apply_homography, flip_matrix, homography_flow, pixel_grid,
                                          random_homography, scale_matrix, translation_matrix, warp_image)

#: image-pyramid scale factor k = 2^(1/s) with s = 4 levels per octave (sec. III-C, following R2D2)
PYRAMID_K = 2.0 ** 0.25


@dataclass
class AugmentConfig:
    """Augmentation hyperparameters (sec. III-C, eq. 14; names as in Tables 4-6).

    min_edge, max_edge: range of image 1's shortest edge after step 1 (paper: 256-1024 px; the
        lower end is raised to the crop size so a crop never needs padding on image 1).
    pyramid_k: k of step 2; the residual scale difference lies in [k^-1/2, k^1/2] (1 = none).
    flip: joint horizontal flip with probability 1/2 (step 5).
    noise: lambda_n, amplitude of the uniform pixel noise (step 6).
    gain: lambda_g, maximum exposure gain (step 7; not reported in the paper, 1.2 in the authors'
        published configs).
    rotation_deg: lambda_r of eq. 14, degrees. projection: lambda_p of eq. 14.
    student_gain: lambda_g^st (LAFE only). student_noise: lambda_sigma^st (LAFE only).
    student_gamma: lambda_gamma^st (LAFE only; not in the paper): the student's copy raised to a power
        gamma with ln gamma ~ U(-ln lambda, ln lambda) before its gain (1 = off).
    """

    min_edge: int = 256
    max_edge: int = 1024
    pyramid_k: float = PYRAMID_K
    flip: bool = True
    noise: float = 0.0
    gain: float = 1.2
    rotation_deg: float = 17.4
    projection: float = 0.701
    student_gain: float = 1.0
    student_noise: float = 0.0
    student_gamma: float = 1.0

    def check(self) -> "AugmentConfig":
        if not 0 < self.min_edge <= self.max_edge:
            raise ValueError(f"augment: need 0 < min_edge <= max_edge, got {self.min_edge}, {self.max_edge}")
        if self.pyramid_k < 1 or self.gain < 1 or self.student_gain < 1 or self.student_gamma < 1:
            raise ValueError("augment: pyramid_k, gain, student_gain and student_gamma must be >= 1 (1 = off)")
        if self.noise < 0 or self.student_noise < 0 or self.rotation_deg < 0:
            raise ValueError("augment: noise, student_noise and rotation_deg must be >= 0")
        if not 0 <= self.projection < 1:
            # lambda_p >= 1 lets 1 + p1 + p2 reach 0 (a corner at infinity) in the negative branch
            raise ValueError(f"augment: projection (lambda_p) must be in [0, 1), got {self.projection}")
        return self


@dataclass
class AugmentedPair:
    """One training pair. image1, image2: (c, c) float32 in [0, 1]; aflow: (c, c, 2) float32, for each
    pixel of crop 1 its position in crop 2 (NaN = none); A1, A2: (3, 3) maps from the original image
    pixel coordinates to the crop coordinates."""

    image1: np.ndarray
    image2: np.ndarray
    aflow: np.ndarray
    A1: np.ndarray
    A2: np.ndarray


def synthetic_pair(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pair from one image by ``H_rnd`` (sec. III-C): (image2 (H, W), flow (H, W, 2), H (3, 3))."""
    h, w = image.shape
    H = random_homography(rng, w, h, cfg.rotation_deg, cfg.projection)
    return warp_image(image, H, (h, w)), homography_flow(H, (h, w), (h, w)), H


# ------------------------------------------------------------------ resampling

def resize_crop(image: np.ndarray, new_wh: tuple[int, int], offset: tuple[int, int], crop: int,
                flip: bool) -> np.ndarray:
    """Resize to ``new_wh``, take the ``crop`` x ``crop`` window whose top-left pixel is ``offset``
    (zeros where it leaves the image), optionally flip it horizontally. Matches
    ``flip_matrix @ translation(-offset) @ scale_matrix`` exactly."""
    h, w = image.shape
    if (new_wh[0], new_wh[1]) != (w, h):
        shrink = new_wh[0] < w and new_wh[1] < h
        image = cv2.resize(np.ascontiguousarray(image, np.float32), new_wh,
                           interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    out = np.zeros((crop, crop), np.float32)
    ox, oy = offset
    x0, y0 = max(ox, 0), max(oy, 0)
    x1, y1 = min(ox + crop, new_wh[0]), min(oy + crop, new_wh[1])
    if x1 > x0 and y1 > y0:
        out[y0 - oy:y1 - oy, x0 - ox:x1 - ox] = image[y0:y1, x0:x1]
    return out[:, ::-1].copy() if flip else out


def sample_flow(flow: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear sample of ``flow`` (H, W, 2) at ``pts`` (..., 2) (x, y); NaN where a neighbour with
    non-zero weight has no correspondence or the point is outside the map."""
    h, w = flow.shape[:2]
    x, y = pts[..., 0], pts[..., 1]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    out = np.zeros(pts.shape[:-1] + (2,), np.float64)
    bad = np.zeros(pts.shape[:-1], np.float64)
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        xi = np.where(inside, xi, 0).astype(np.intp)
        yi = np.where(inside, yi, 0).astype(np.intp)
        v = flow[yi, xi].astype(np.float64)
        ok = inside & np.isfinite(v).all(axis=-1)
        out += np.where(ok[..., None], v, 0.0) * wgt[..., None]
        bad += np.where(ok, 0.0, wgt)
    out[~(bad < 1e-9)] = np.nan  # also NaN where pts itself is NaN
    return out


def transform_flow(flow: np.ndarray, A1: np.ndarray, A2: np.ndarray, crop1: tuple[int, int],
                   crop2: tuple[int, int]) -> np.ndarray:
    """``aflow(p) = A2 flow(A1^-1 p)`` on the (h1, w1) grid of crop 1, NaN outside the (h2, w2) crop 2."""
    q = apply_homography(np.linalg.inv(A1), pixel_grid(*crop1))
    f = apply_homography(A2, sample_flow(flow, q))
    h2, w2 = crop2
    inside = (f[..., 0] >= -0.5) & (f[..., 0] <= w2 - 0.5) & (f[..., 1] >= -0.5) & (f[..., 1] <= h2 - 0.5)
    f[~inside] = np.nan
    return f.astype(np.float32)


# ------------------------------------------------------------------ correspondence statistics

def local_scale(flow: np.ndarray) -> np.ndarray:
    """(H, W) local scale of image 2 relative to image 1, ``sqrt|det J|`` of the flow's Jacobian from
    forward differences; NaN where a 2x2 block of pixels lacks a correspondence (and on the last
    row and column)."""
    out = np.full(flow.shape[:2], np.nan, np.float64)
    f = flow.astype(np.float64)
    dx = f[:-1, 1:] - f[:-1, :-1]   # d flow / dx
    dy = f[1:, :-1] - f[:-1, :-1]   # d flow / dy
    out[:-1, :-1] = np.sqrt(np.abs(dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0]))
    return out


def relative_scale(flow: np.ndarray, where: np.ndarray | None = None) -> float:
    """Median :func:`local_scale` over the pixels ``where`` (bool (H, W); default all) that have one;
    1 when there are none."""
    s = local_scale(flow)
    s = s[where] if where is not None else s.ravel()
    s = s[np.isfinite(s)]
    return float(np.median(s)) if s.size else 1.0


def _histogram(pts: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    """(H, W) count of points (N, 2) per nearest pixel; points outside are dropped."""
    w, h = wh
    xi, yi = np.rint(pts[:, 0]).astype(np.intp), np.rint(pts[:, 1]).astype(np.intp)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    return np.bincount(yi[ok] * w + xi[ok], minlength=w * h).reshape(h, w).astype(np.float64)


def window_counts(hist: np.ndarray, crop: int) -> tuple[np.ndarray, int, int]:
    """Sum of ``hist`` (H, W) under every crop x crop window, including windows that stick out of a
    side shorter than the crop. Returns (counts (ny, nx), ox0, oy0): the window at counts[j, i] has
    its top-left pixel at (ox0 + i, oy0 + j)."""
    h, w = hist.shape
    px, py = max(0, crop - w), max(0, crop - h)
    padded = np.pad(hist, ((py, py), (px, px)))
    ii = np.pad(padded.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    c = crop
    counts = ii[c:, c:] - ii[:-c, c:] - ii[c:, :-c] + ii[:-c, :-c]
    return counts, -px, -py


def best_window(hist: np.ndarray, crop: int) -> tuple[int, int]:
    """Top-left (x, y) of the crop window holding most of ``hist``; ties go to the window whose centre
    is nearest the histogram's centre of mass (a deterministic, unbiased choice)."""
    counts, ox0, oy0 = window_counts(hist, crop)
    best = np.argwhere(counts >= counts.max() - 1e-9)  # (k, 2) as (j, i)
    if len(best) > 1:
        total = hist.sum()
        if total > 0:
            ys, xs = np.indices(hist.shape)
            cx, cy = (hist * xs).sum() / total, (hist * ys).sum() / total
        else:
            cx, cy = (hist.shape[1] - 1) / 2, (hist.shape[0] - 1) / 2
        centres = best[:, ::-1] + np.array([ox0, oy0]) + (crop - 1) / 2
        best = best[[int(np.argmin(((centres - [cx, cy]) ** 2).sum(1)))]]
    j, i = best[0]
    return int(ox0 + i), int(oy0 + j)


def random_window(hist: np.ndarray, crop: int, rng: np.random.Generator) -> tuple[int, int]:
    """Top-left (x, y) of a crop window drawn with probability proportional to the counts it holds
    (uniform when there are none)."""
    counts, ox0, oy0 = window_counts(hist, crop)
    p = counts.ravel()
    p = p / p.sum() if p.sum() > 0 else np.full(p.size, 1.0 / p.size)
    k = int(rng.choice(p.size, p=p))
    j, i = divmod(k, counts.shape[1])
    return int(ox0 + i), int(oy0 + j)


def _in_window(pts: np.ndarray, offset: tuple[int, int], crop: int) -> np.ndarray:
    """Which points (N, 2) fall, rounded to their pixel, in the crop window at ``offset``."""
    x, y = np.rint(pts[:, 0]), np.rint(pts[:, 1])
    return (x >= offset[0]) & (x < offset[0] + crop) & (y >= offset[1]) & (y < offset[1] + crop)


def _valid_points(flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(src (N, 2), dst (N, 2)) float64 of the pixels of image 1 that have a correspondence."""
    ok = np.isfinite(flow).all(axis=-1)
    ys, xs = np.nonzero(ok)
    return np.stack([xs, ys], 1).astype(np.float64), flow[ok].astype(np.float64)


def _scaled_size(w: int, h: int, s: float) -> tuple[int, int]:
    return max(1, int(round(w * s))), max(1, int(round(h * s)))


def _photometric(img: np.ndarray, rng: np.random.Generator, noise: float, gain: float) -> np.ndarray:
    if noise > 0:
        img = img + rng.uniform(-noise, noise, img.shape).astype(np.float32)
    if gain > 1:
        img = img * np.float32(math.exp(rng.uniform(-math.log(gain), math.log(gain))))
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _check_pair(image1: np.ndarray, image2: np.ndarray, flow: np.ndarray) -> None:
    if image1.ndim != 2 or image2.ndim != 2:
        raise ValueError(f"augment: images must be (H, W), got {image1.shape} and {image2.shape}")
    if flow.shape != image1.shape + (2,):
        raise ValueError(f"augment: flow has shape {flow.shape}, expected {image1.shape + (2,)} (image 1's size)")


# ------------------------------------------------------------------ pipelines

class PairAugmenter:
    """The seven-step paired pipeline of sec. III-C; ``crop`` is the square training crop size."""

    def __init__(self, cfg: AugmentConfig, crop: int, scale_range: float = 1.0):
        self.cfg = cfg.check()
        if crop < 8:
            raise ValueError(f"augment: crop must be >= 8 px, got {crop}")
        if not (math.isfinite(scale_range) and scale_range >= 1.0):
            raise ValueError(f"augment: scale_range must be >= 1, got {scale_range}")
        self.crop = int(crop)
        # not in the paper: step 2 then also scales image 2 by a factor log-uniform in [1/scale_range, scale_range]
        # (1 = the paper's pipeline, which brings the pair to the same scale up to pyramid_k)
        self.scale_range = float(scale_range)

    def geometry(self, shape1: tuple[int, int], shape2: tuple[int, int], flow: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, tuple, tuple, bool]:
        """Steps 1-5 as matrices: (A1, A2, (size1, offset1), (size2, offset2), flip)."""
        cfg, c = self.cfg, self.crop
        (h1, w1), (h2, w2) = shape1, shape2
        lo = max(cfg.min_edge, c)
        edge = rng.uniform(lo, max(lo, cfg.max_edge))                          # step 1
        size1 = _scaled_size(w1, h1, edge / min(w1, h1))
        S1 = scale_matrix((w1, h1), size1)
        src, dst = _valid_points(flow)
        src_s = apply_homography(S1, src)
        # step 3 depends on step 1 only, so it is drawn first: step 2 can then measure the relative
        # scale where it matters, on crop 1's correspondences (a perspective pair's scale varies)
        off1 = random_window(_histogram(src_s, size1), c, rng)                # step 3
        inside = _in_window(src_s, off1, c)
        where = np.zeros((h1, w1), bool)
        where[src[inside, 1].astype(np.intp), src[inside, 0].astype(np.intp)] = True
        log_k = math.log(cfg.pyramid_k) / 2                                    # step 2
        k_rnd = math.exp(rng.uniform(-log_k, log_k)) if log_k > 0 else 1.0
        if self.scale_range > 1.0:  # drawn only then, so the paper's pipeline keeps its random stream
            k_rnd *= math.exp(rng.uniform(-math.log(self.scale_range), math.log(self.scale_range)))
        rel = relative_scale(flow, where) if inside.any() else relative_scale(flow)
        size2 = _scaled_size(w2, h2, k_rnd * (size1[0] / w1) / rel)
        S2 = scale_matrix((w2, h2), size2)
        dst_s = apply_homography(S2, dst)
        off2 = best_window(_histogram(dst_s[inside], size2), c)                # step 4
        flip = bool(cfg.flip and rng.random() < 0.5)                           # step 5
        F = flip_matrix(c) if flip else np.eye(3)
        A1 = F @ translation_matrix(-off1[0], -off1[1]) @ S1
        A2 = F @ translation_matrix(-off2[0], -off2[1]) @ S2
        return A1, A2, (size1, off1), (size2, off2), flip

    def __call__(self, image1: np.ndarray, image2: np.ndarray, flow: np.ndarray,
                 rng: np.random.Generator) -> AugmentedPair:
        """image1 (H1, W1), image2 (H2, W2) float32 in [0, 1]; flow (H1, W1, 2) in image-2 pixels."""
        _check_pair(image1, image2, flow)
        c = self.crop
        A1, A2, (size1, off1), (size2, off2), flip = self.geometry(image1.shape, image2.shape, flow, rng)
        crop1 = resize_crop(image1, size1, off1, c, flip)
        crop2 = resize_crop(image2, size2, off2, c, flip)
        aflow = transform_flow(flow, A1, A2, (c, c), (c, c))
        crop1 = _photometric(crop1, rng, self.cfg.noise, 1.0)                  # step 6
        crop2 = _photometric(crop2, rng, self.cfg.noise, self.cfg.gain)        # steps 6, 7
        return AugmentedPair(crop1, crop2, aflow, A1, A2)


def validation_size(w: int, h: int, cfg: AugmentConfig, crop: int) -> tuple[int, int]:
    """Deterministic resize of sec. III-C validation: shortest edge clamped to [min_edge, max_edge]
    (the lower end raised to the crop size)."""
    lo = max(cfg.min_edge, crop)
    short = min(w, h)
    target = min(max(short, lo), max(lo, cfg.max_edge))
    return (w, h) if target == short else _scaled_size(w, h, target / short)


def validation_pair(image1: np.ndarray, image2: np.ndarray, flow: np.ndarray, cfg: AugmentConfig,
                    crop: int) -> AugmentedPair:
    """Validation pair for HAFE (sec. III-C): each image resized by :func:`validation_size`, crop 1 at
    the window with most correspondences, crop 2 at the window with most of crop 1's correspondences
    (greedy version of the joint maximisation). No flip, noise or gain."""
    _check_pair(image1, image2, flow)
    (h1, w1), (h2, w2) = image1.shape, image2.shape
    size1, size2 = validation_size(w1, h1, cfg, crop), validation_size(w2, h2, cfg, crop)
    S1, S2 = scale_matrix((w1, h1), size1), scale_matrix((w2, h2), size2)
    src, dst = _valid_points(flow)
    src_s, dst_s = apply_homography(S1, src), apply_homography(S2, dst)
    off1 = best_window(_histogram(src_s, size1), crop)
    inside = _in_window(src_s, off1, crop)
    off2 = best_window(_histogram(dst_s[inside], size2), crop)
    A1 = translation_matrix(-off1[0], -off1[1]) @ S1
    A2 = translation_matrix(-off2[0], -off2[1]) @ S2
    return AugmentedPair(resize_crop(image1, size1, off1, crop, False), resize_crop(image2, size2, off2, crop, False),
                         transform_flow(flow, A1, A2, (crop, crop), (crop, crop)), A1, A2)


@dataclass
class AugmentedSingle:
    """One LAFE sample: teacher (c, c) and student (c, c) float32 images in [0, 1] (same geometry)."""

    teacher: np.ndarray
    student: np.ndarray


class SingleImageAugmenter:
    """The six-step LAFE pipeline of sec. III-C plus the student-only gain and Gaussian noise."""

    def __init__(self, cfg: AugmentConfig, crop: int):
        self.cfg = cfg.check()
        if crop < 8:
            raise ValueError(f"augment: crop must be >= 8 px, got {crop}")
        self.crop = int(crop)

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> AugmentedSingle:
        """image (H, W) float32 in [0, 1]."""
        if image.ndim != 2:
            raise ValueError(f"augment: image must be (H, W), got {image.shape}")
        cfg, c = self.cfg, self.crop
        h, w = image.shape
        H = random_homography(rng, w, h, cfg.rotation_deg, cfg.projection)   # step 1
        warped = warp_image(image, H, (h, w))
        lo = max(cfg.min_edge, c)                                             # step 2
        size = _scaled_size(w, h, rng.uniform(lo, max(lo, cfg.max_edge)) / min(w, h))
        off = (int(rng.integers(0, size[0] - c + 1)), int(rng.integers(0, size[1] - c + 1)))  # step 3
        flip = bool(cfg.flip and rng.random() < 0.5)                          # step 4
        teacher = _photometric(resize_crop(warped, size, off, c, flip), rng, cfg.noise, cfg.gain)  # 5, 6
        return AugmentedSingle(teacher, student_view(teacher, rng, cfg))


def student_view(teacher: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """The student's copy of a teacher crop: its own gamma (``student_gamma``, when set), gain
    (``student_gain``) and Gaussian noise (``student_noise``), clipped to [0, 1]; float32 of the crop's shape."""
    student = np.array(teacher, np.float32)
    if cfg.student_gamma > 1:  # drawn only when set, so the gain and noise draws of other configs stay as they were
        g = math.log(cfg.student_gamma)
        student = np.power(np.clip(student, 0.0, 1.0), np.float32(math.exp(rng.uniform(-g, g))))
    student = _photometric(student, rng, 0.0, cfg.student_gain)
    if cfg.student_noise > 0:
        student = np.clip(student + rng.normal(0.0, cfg.student_noise, student.shape).astype(np.float32), 0, 1)
    return student.astype(np.float32)


def validation_single(image: np.ndarray, cfg: AugmentConfig, crop: int) -> np.ndarray:
    """Validation image for LAFE: :func:`validation_size` resize and a central crop, (c, c) float32."""
    h, w = image.shape
    size = validation_size(w, h, cfg, crop)
    off = ((size[0] - crop) // 2, (size[1] - crop) // 2)
    return resize_crop(image, size, off, crop, False)
