"""LAFE distillation loss (sec. III-B-2, eq. 13) with learned multitask weights (Kendall et al.).

    L_LAFE = e^-w1 mean_cells ||δ_s - δ_t||²  +  2 e^-w2 mean_pixels BCE(K_s, K_t)  +  w1 + w2      (13)

* Detection target ``K_t``: the product of the teacher's two R2D2 heads, repeatability x
  reliability (``det_t * qlt_t``); a teacher without a reliability head returns ``qlt = 1``
  (DESIGN.md), so the same code serves a DISK teacher. BCE is per pixel at input resolution.
* Descriptor target ``δ_t``: the teacher's stride-1 descriptors **average-pooled** over each of
  the student's ``s x s`` cells (``s = 8``) and re-normalised to unit length. Why pooling rather than
  sampling at the cell centres: the student's coarse map is read by bilinear interpolation anywhere
  inside a cell, so a cell value stands for the whole cell; the normalised mean is the unit vector
  closest (in summed squared distance, i.e. maximum summed cosine) to all the teacher's descriptors
  of the cell, whereas a centre sample is one point of a field that varies at the pixel scale and
  would alias it. The pooled value sits at the cell centre ``s k + (s - 1) / 2`` in input pixels,
  where the student's cell value is placed when its map is interpolated (pixel centres at integers).
* "Sum" in eq. 13 is taken as the mean over cells (descriptors) and over pixels (detection), so
  the loss and the learned weights do not depend on the image or batch size; with a mean, the
  weights settle at ``w1 = log(mean descriptor error)`` and ``w2 = log(2 mean BCE)``.

Cell-level targets (``detection_target="cell"``, ``descriptor_target="peak"``; not in the paper): a
teacher whose detection map is near binary and placed at the pixel scale (DISK: median 0, 99th
percentile 0.98) cannot be followed pixel by pixel from the student's stride-8 features; the pixel BCE
then settles on a blurred map that hardly passes the 0.5 detection threshold (docs/training.md). The
cell target splits detection as the student's cell does it:

    L_det = mean_cells BCE(max_{p in c} K_s(p), max_{p in c} K_t(p))
            + mean_{cells with max K_t >= 0.5} -log( K_s(p*_c) / sum_{p in c} K_s(p) )

with ``p*_c`` the teacher's maximum in cell ``c``: whether a cell holds a keypoint, and where in it.

Two variants of that term (issue 14's cell diagnosis: with the student's descriptors, the teacher's
choice of cells and the student's places in them score 16.6 % on validation, the student's own 12.5 %,
the teacher's cells and places 22.2 %, ``tools/val_score.py --cells``). Extraction keeps the N best
candidates by score, about 6 % of the cells at N = 0.001 h w, while the teacher scores more than half of
all cells above 0.5 (bank of 12 000 crops: median odds ``K / (1 - K)`` of a cell maximum 12, its 94th
percentile 66): the BCE above hardly tells 0.92 from 0.985, which is the difference between a cell
outside and inside the top N. With eq. (1), ``K = s / (1 + s)`` for ``s = softplus(x)``, so the odds
``K / (1 - K) = s`` and the log-odds ``log s`` is what ranks. ``presence="logodds"`` regresses the cell
maxima's log-odds, clipped to [``LOGODDS_MIN``, ``LOGODDS_MAX``] (below, the empty sky's differences
are noise):

    L_presence = mean_cells ( clip(log s_s(c)) - clip(log s_t(c)) )²,   s(c) = K(c) / (1 - K(c)) at the cell maximum

and ``location="odds"`` takes the share in the cell over the odds rather than the scores, so one
pixel's share can approach 1 without driving the other 63 scores to 0:

    L_location = mean_{held c} -log( s_s(p*_c) / sum_{p in c} s_s(p) )

``location_top < 1`` (session 18's diagnosis: the student picks the teacher's cells but not the places in
them, ``--cells``: its cells with the teacher's places 20.7 %, its own 17.8 %) takes that mean over the held
cells among each image's top ``location_top`` share by the teacher's cell maximum only, the cells extraction
keeps, rather than over the half of all cells the teacher holds.
The "peak" descriptor target is the teacher's descriptor at ``p*_c`` (the point the student will detect
there) instead of the cell mean.

Descriptor options (not in the paper; issue 14's diagnosis: with the teacher's keypoints and the
student's descriptors the M-Score is a fifth of the teacher's, so the descriptor is the bottleneck):
``descriptor_sampling="bilinear"`` reads the student's map at ``p*_c`` as extraction does, so training
sees what matching sees; ``descriptor_cells="held"`` averages only over cells where the teacher has a
keypoint (the empty sky and shadows no longer dilute the term); ``descriptor_loss="infonce"`` replaces
the squared distance by a contrast over each image's keypoints:

    L_des = mean_{held c} -log( exp(<δ_s(c), δ_t(c)> / T) / sum_{held k, same image} exp(<δ_s(c), δ_t(k)> / T) )

which asks what nearest-neighbour matching needs (the student's descriptor nearer its own teacher
descriptor than any other keypoint's) rather than an exact copy of a 128-d field the stride-8 student
cannot reproduce.

Scale views (``scale_views > 0``; not in the paper; issue 14: on the held-out same-Sun pairs the student
scored ~0 on every pair whose camera distance changes by ~45 %, where RootSIFT keeps 30-50 %): the
trainer also runs the student on its image resized by a factor ``s`` drawn uniformly in
``[scale_views, 1]`` and the loss asks the same of that view at the teacher's peaks ``p*_c`` moved
with the image (same normalised coordinates):

    L_scale = InfoNCE( δ_view(s p*_c), δ_t(c) )  +  mean_cells ( clip(log s_view(s p*_c)) - clip(log s_t(c)) )²

the student's descriptor of the rescaled view against the teacher's of the original (the contrast of
``descriptor_loss="infonce"``), and the log-odds of the view's detection map, max-pooled over 3x3
pixels (a peak one pixel off after resampling still counts), against the teacher's cell maxima:
the rescaled image should fire where the original's keypoints went and describe them as at the
original scale. Both terms carry eq. 13's learned weights, times ``scale_weight``; ``scale_detection=False``
keeps the descriptor term alone (the view's detection term is still logged); ``scale_target="student"``
contrasts the view's descriptors with the student's own at the same peaks of the original (detached)
instead of the teacher's, which is what matching across scales compares. The trainer runs the view
with the normalisation layers' running statistics frozen, so evaluation normalises as for the main view.

Jitter (``descriptor_jitter = j > 0`` pixels; not in the paper; session 19): the student's descriptor is read
at ``p*_c + u``, ``u`` uniform in ``[-j, j]²`` drawn anew per cell and step, in both views. Matching reads two
views at keypoints that are found again a pixel or two apart, but the terms above ask the map only at the exact
peak; a fixed 3x3 smoothing of the trained student's stride-8 map raised held-out M-Score by 1.6 / 0.9 / 0.5
points (LAFE ``desc_blur``), and training with that filter in place trained the gain away again.

Shifted views (``shift_views = n > 0`` pixels, with ``scale_views``; not in the paper; session 19): the trainer
also translates the resized view by ``(dx, dy)``, whole pixels uniform in ``[-n, n]``, edges replicated, and the view
terms read it at the peaks moved by the same amount (the view dict's ``offset``, in grid units). In two camera images
the same surface point falls at different phases of the student's 8-pixel grid; a fixed smoothing of the stride-8
map (LAFE ``desc_blur``) gained on every held-out subset, which says the map changes with that phase.

Pair views (``pair_weight > 0``, with a pair bank; not in the paper; session 20): the scale views above ask for
invariance to a synthetic resize only, and the students did not inherit the teacher's scale invariance on the
held-out far pairs. A pair bank (train/teacher_bank.py) stores crops of the training *pairs* — rendered views of
the same body under another pose, distance and Sun, and ``H_rnd`` pairs — with the teacher run on image 1 and
``cell_flow``, where each of its cell peaks ``p*_c`` lands in image 2. The student also runs on image 2 and is
asked, there, for the teacher's descriptor of image 1:

    L_pair = InfoNCE( δ_2(flow(p*_c)), δ_t(c) )      over held cells whose peak has a correspondence in image 2

(the contrast of ``descriptor_loss="infonce"``, negatives the same image's other held cells), weighted like the
descriptor term, times ``pair_weight``. With the main term (``δ_1(p*_c) ≈ δ_t(c)``) it asks what matching compares:
the student's descriptors of the same surface point in two real views. ``pair_target="student"`` contrasts
image 2 with the student's own descriptors of image 1 at the peaks instead (``InfoNCE(δ_2(flow(p*_c)), δ_1(p*_c))``,
gradients through both: what nearest-neighbour matching compares), ``"both"`` adds the two. ``pair_detection`` adds
a repeatability term: the student's 3x3-max detection of image 2 at ``flow(p*_c)`` against the teacher's peak
value of image 1, squared log-odds difference over the same cells, weighted like the detection term.

Shift consistency (``shift_consistency > 0``; not in the paper; session 21): the stride-8 student is not
equivariant to translations that are not whole cells (Moon crops translated by 1-4 px keep 47-59 % of its
keypoints within 2 px, against 75-86 % for the stride-1 teacher), and two camera views put the same surface at
any phase of its grid. The student also runs on its crop translated by ``(dx, dy)`` whole pixels (uniform in
``[-n, n]``, ``n = shift_consistency_px``, one draw per step) and is asked for the same map, translated:

    L_shift = mean_p ( logodds K_v(p + d) - sg[logodds K(p)] )²  +  InfoNCE( δ_v(p*_c + d), δ_t(c) )

(log-odds clipped as the presence term's; ``sg`` = no gradient; pixels within ``n + 1`` of an edge left out),
weighted like the detection and descriptor terms, times ``shift_consistency``. ``shift_dense > 0`` (session 22)
adds, weighted like the descriptor terms, a dense self-consistency of the descriptor map between the peaks,
where the other view's keypoint may land:

    L_dense = mean_{p in held cells, every shift_dense_step px} ( 1 - < δ_v(p + d), sg[δ(p)] > )

``w1`` and ``w2`` are ``nn.Parameter`` scalars (initialised to 0, as the paper's multitask
weights); pass this module's parameters to the optimiser together with the student's. The teacher
outputs are detached. The student's dense descriptors must be unit vectors (the model's ``des``);
the teacher's are pooled first and normalised after, so either form serves as the teacher's.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from astrofeat.losses.common import loss_dtype, unpack_output

CELL_TARGET_KEYS = ("cell_max", "cell_index", "cell_des")  # teacher_cell_targets(): a teacher bank's entries
DETECTION_THRESHOLD = 0.5  # a teacher cell "holds a keypoint" where its maximum passes extraction's threshold
LOGODDS_MIN, LOGODDS_MAX = -5.0, 8.0  # clip of the presence="logodds" targets: K = 0.0067 ... 0.99966


@dataclass
class DistillLossConfig:
    """Initial values of eq. 13's learned weights (the loss has no other hyperparameter, sec. V-A-3)."""

    w1_init: float = 0.0  # descriptor-term weight, e^-w1
    w2_init: float = 0.0  # detection-term weight, 2 e^-w2
    detection_target: str = "pixel"  # 'pixel' (eq. 13: BCE per pixel) or 'cell' (cell max + location in it)
    descriptor_target: str = "pool"  # 'pool' (cell mean of the teacher's) or 'peak' (at the teacher's cell maximum)
    # how the student's descriptor is read for a 'peak' target: 'cell' (its cell value) or 'bilinear'
    # (interpolated at the peak, as extraction reads it: extract.detect.sample_descriptors)
    descriptor_sampling: str = "cell"
    descriptor_cells: str = "all"  # cells the descriptor term averages over: 'all' or 'held' (teacher peak >= 0.5)
    # 'l2' (eq. 13's squared distance) or 'infonce' (contrastive: cross-entropy of the student's
    # descriptor against all teacher descriptors of the image's held cells, temperature below)
    descriptor_loss: str = "l2"
    temperature: float = 0.1
    # negatives of the InfoNCE term: the other keypoints of the same image ('image') or of the whole
    # batch ('batch': more negatives, from other crops too)
    descriptor_negatives: str = "image"
    # cell detection target only: 'bce' (BCE of the cell maxima) or 'logodds' (squared error of their
    # clipped log-odds, the quantity that ranks cells for the top N); where in the cell: 'score' (share of the
    # scores K) or 'odds' (share of the odds K / (1 - K))
    presence: str = "bce"
    location: str = "score"
    # the share of each image's cells, ranked by the teacher's cell maximum, whose place the location term
    # asks for (1 = every held cell; extraction keeps ~6 % of the cells at N = 0.001 h w, module docstring)
    location_top: float = 1.0
    # the student's cell side in pixels (0 = its descriptor map's stride; LAFE with ``fine`` has stride-4
    # descriptors and 8x8 cells: 8). A teacher bank's targets name their cells themselves.
    cell: int = 0
    # a second, rescaled view of the student's image (module docstring, "Scale views"): its smallest scale
    # (the view's side is s times the crop's, s uniform in [scale_views, 1]; 0 = no second view) and the
    # weight of its two terms
    scale_views: float = 0.0
    scale_weight: float = 1.0
    scale_detection: bool = True  # the view's detection term (False: its descriptor term alone)
    # what the view's descriptors are contrasted with: the teacher's descriptors ('teacher') or the student's
    # own on the original (detached, 'student': matching compares the student with itself across scales)
    scale_target: str = "teacher"
    # the scale view also translated by a whole number of pixels, uniform in [-shift_views, shift_views] per axis
    # and step (module docstring, "Shifted views"; 0 = not shifted): the content lands at another phase of the
    # student's 8-pixel grid, as in a second camera image
    shift_views: int = 0
    # the student's descriptor is read this many pixels (at most, uniform per axis) away from the teacher's peak
    # (0 = at the peak; module docstring, "Jitter"): a keypoint found again in another view is not at exactly
    # the same pixel, so the map should not change within that distance
    descriptor_jitter: float = 0.0
    # weight of the pair-view term (module docstring, "Pair views"; 0 = off): the student on image 2 of a pair
    # bank's entry, read where the teacher's peaks of image 1 land, against the teacher's descriptors there
    pair_weight: float = 0.0
    # what image 2's descriptors are contrasted with (module docstring, "Pair views"): the teacher's of image 1
    # ('teacher'), the student's own of image 1 ('student': both read by the student, as matching compares them),
    # or both terms ('both')
    pair_target: str = "teacher"
    # the pair's detection term (module docstring): the student's detection on image 2, near where image 1's
    # teacher peaks land, in log-odds against the teacher's peak value (False: the descriptor term alone)
    pair_detection: bool = False
    # weight of the shift-consistency term (module docstring, "Shift consistency"; 0 = off): the student on its
    # crop translated by up to ``shift_consistency_px`` whole pixels per axis must give the same detection map,
    # translated, and the same descriptors at the moved peaks
    shift_consistency: float = 0.0
    shift_consistency_px: int = 7
    # dense descriptor self-consistency inside the shift term (module docstring; 0 = off): the view's descriptors
    # every ``shift_dense_step`` px of the held cells against the student's own (detached) at the unmoved places
    shift_dense: float = 0.0
    shift_dense_step: int = 4

    def __post_init__(self) -> None:
        def one_of(name: str, allowed: tuple[str, ...]) -> None:
            if getattr(self, name) not in allowed:
                raise ValueError(f"loss.config.{name} must be one of {allowed}, got {getattr(self, name)!r}")

        one_of("detection_target", ("pixel", "cell"))
        one_of("descriptor_target", ("pool", "peak"))
        one_of("descriptor_sampling", ("cell", "bilinear"))
        one_of("descriptor_cells", ("all", "held"))
        one_of("descriptor_loss", ("l2", "infonce"))
        one_of("descriptor_negatives", ("image", "batch"))
        one_of("presence", ("bce", "logodds"))
        one_of("location", ("score", "odds"))
        one_of("scale_target", ("teacher", "student"))
        one_of("pair_target", ("teacher", "student", "both"))
        if self.shift_views < 0 or (self.shift_views and not self.scale_views):
            raise ValueError(f"loss.config.shift_views translates the scale view: it needs scale_views > 0 and a "
                             f"shift >= 0 pixels, got shift_views={self.shift_views}, scale_views={self.scale_views}")
        if self.descriptor_jitter < 0:
            raise ValueError(f"loss.config.descriptor_jitter must be >= 0 pixels, got {self.descriptor_jitter}")
        if self.descriptor_jitter and self.descriptor_sampling != "bilinear":
            raise ValueError("loss.config.descriptor_jitter reads the map between cells: it needs "
                             "descriptor_sampling='bilinear'")
        if self.cell < 0:
            raise ValueError(f"loss.config.cell must be 0 (the descriptor stride) or a cell side, got {self.cell}")
        if not 0.0 < self.location_top <= 1.0:
            raise ValueError(f"loss.config.location_top must be in (0, 1], got {self.location_top}")
        if (self.presence, self.location, self.location_top) != ("bce", "score", 1.0) and self.detection_target != "cell":
            raise ValueError("loss.config.presence, location and location_top apply to detection_target='cell' only")
        if self.descriptor_negatives != "image" and self.descriptor_loss != "infonce":
            raise ValueError("loss.config.descriptor_negatives applies to descriptor_loss='infonce' only")
        if self.descriptor_sampling == "bilinear" and self.descriptor_target != "peak":
            raise ValueError("loss.config.descriptor_sampling='bilinear' needs descriptor_target='peak' "
                             "(a pooled target has no point to sample at)")
        if self.descriptor_loss == "infonce" and self.descriptor_cells != "held":
            raise ValueError("loss.config.descriptor_loss='infonce' needs descriptor_cells='held' (the "
                             "contrast is between keypoint cells)")
        if self.pair_weight < 0:
            raise ValueError(f"loss.config.pair_weight must be >= 0, got {self.pair_weight}")
        if self.shift_consistency < 0 or self.shift_consistency_px < 1:
            raise ValueError(f"loss.config.shift_consistency must be >= 0 and shift_consistency_px >= 1, got "
                             f"{self.shift_consistency}, {self.shift_consistency_px}")
        if self.shift_dense < 0 or self.shift_dense_step < 1 or (self.shift_dense and not self.shift_consistency):
            raise ValueError(f"loss.config.shift_dense is a part of the shift term: it needs shift_consistency > 0, "
                             f"a weight >= 0 and shift_dense_step >= 1, got shift_dense={self.shift_dense}, "
                             f"shift_dense_step={self.shift_dense_step}, shift_consistency={self.shift_consistency}")
        if not self.temperature > 0:
            raise ValueError(f"loss.config.temperature must be > 0, got {self.temperature}")
        if not (self.scale_views == 0.0 or 0.0 < self.scale_views <= 1.0) or self.scale_weight < 0:
            raise ValueError(f"loss.config.scale_views must be 0 (off) or in (0, 1] and scale_weight >= 0, got "
                             f"{self.scale_views}, {self.scale_weight}")
        for name in ("scale_views", "pair_weight", "shift_consistency"):
            if getattr(self, name) and (self.detection_target, self.descriptor_sampling, self.descriptor_loss) != (
                    "cell", "bilinear", "infonce"):
                raise ValueError(f"loss.config.{name} needs detection_target='cell', descriptor_sampling='bilinear' "
                                 f"and descriptor_loss='infonce' (its terms read the teacher's cell peaks)")


def pool_teacher_descriptors(des_t: Tensor, size: tuple[int, int]) -> Tensor:
    """Teacher descriptors ``(B, D, H, W)`` average-pooled to the student's cells ``size = (H/s, W/s)``, unit length.

    ``H`` must be ``s (H/s)`` or, when the student rounds partial cells up, ``ceil(H / s) = H/s``;
    a partial edge cell is averaged over the pixels it holds.
    """
    h, w = des_t.shape[2:]
    hs, ws = size
    if (h, w) == (hs, ws):
        return F.normalize(loss_dtype(des_t), dim=1)
    stride = max(round(h / hs), 1)
    fits_floor = (h // stride, w // stride) == (hs, ws)
    fits_ceil = (-(-h // stride), -(-w // stride)) == (hs, ws)
    if not (fits_floor or fits_ceil):
        raise ValueError(f"teacher['des'] {tuple(des_t.shape)} cannot be pooled to the student's descriptor "
                         f"grid {size}: expected an integer stride s with H/s, W/s = {size}")
    # pool in the map's own dtype (bf16 under autocast), cast the s²-times smaller result
    pooled = F.avg_pool2d(des_t, stride, stride, ceil_mode=not fits_floor)
    return F.normalize(loss_dtype(pooled), dim=1)


def cell_peaks(det_t: Tensor, cell: int) -> tuple[Tensor, Tensor]:
    """The maximum of ``det_t (B, 1, H, W)`` in each ``cell x cell`` cell and its index in the cell:
    ``(B, 1, H/cell, W/cell)`` values and int64 indices (row-major within the cell, pixel-shuffle order)."""
    cells = F.pixel_unshuffle(det_t, cell)  # (B, cell², H/cell, W/cell), channel k = (k // cell, k % cell)
    value, index = cells.max(dim=1, keepdim=True)
    return value, index


def pick_at_peaks(maps: Tensor, index: Tensor, cell: int) -> Tensor:
    """The values of ``maps (B, C, H, W)`` at each cell's peak ``index (B, 1, H/cell, W/cell)``: ``(B, C, H/cell,
    W/cell)``, as they are (NaN kept)."""
    b, d, h, w = maps.shape
    cells = F.pixel_unshuffle(maps, cell).view(b, d, cell * cell, h // cell, w // cell)
    return cells.gather(2, index.unsqueeze(1).expand(b, d, 1, h // cell, w // cell)).squeeze(2)


def gather_at_peaks(des_t: Tensor, index: Tensor, cell: int) -> Tensor:
    """Teacher descriptors ``(B, D, H, W)`` at each cell's peak ``index (B, 1, H/cell, W/cell)``, unit length."""
    return F.normalize(loss_dtype(pick_at_peaks(des_t, index, cell)), dim=1)


def peak_grid(index: Tensor, cell: int, offset: Tensor | None = None) -> Tensor:
    """``grid_sample`` coordinates ``(B, h, w, 2)`` of each cell's peak ``index (B, 1, h, w)`` (pixel
    ``(cell r + k // cell, cell c + k % cell)`` of the ``cell h x cell w`` image), normalised to [-1, 1]
    with ``align_corners=False``: pixel ``x`` sits at ``2 (x + 0.5) / (cell w) - 1``, so the same grid
    finds the same point in a resized copy of the image, at any size."""
    b, _, h, w = index.shape
    rows = torch.arange(h, device=index.device).view(1, h, 1) * cell + torch.div(index[:, 0], cell, rounding_mode="floor")
    cols = torch.arange(w, device=index.device).view(1, 1, w) * cell + index[:, 0] % cell
    gx = (cols.to(torch.float32) + 0.5) / (w * cell) * 2.0 - 1.0
    gy = (rows.to(torch.float32) + 0.5) / (h * cell) * 2.0 - 1.0
    grid = torch.stack([gx, gy], dim=-1)
    if offset is not None:  # (2,) grid units: the peaks moved with a shifted view
        grid = grid + offset.to(grid.dtype).view(1, 1, 1, 2)
    return grid


def sample_at_peaks(des_s: Tensor, index: Tensor, cell: int, jitter: float = 0.0,
                    offset: Tensor | None = None) -> Tensor:
    """The student's coarse descriptors ``des_s (B, D, h', w')`` read bilinearly at each cell's peak
    ``index (B, 1, h, w)`` (:func:`peak_grid`; ``h', w' = h, w`` for the student's own image, other
    sizes for a resized copy), unit length ``(B, D, h, w)``.

    Same convention as extraction (:func:`astrofeat.extract.detect.bilinear_cells`): cell ``k`` is centred
    on pixel ``s k + (s - 1) / 2``; ``grid_sample`` with ``align_corners=False`` and border padding maps
    pixel ``x`` of the ``s w``-wide input to map coordinate ``(x + 0.5) / s - 0.5``, clipped at the edges.
    """
    grid = peak_grid(index, cell, offset)
    if jitter:  # up to ``jitter`` input pixels along each axis: 2 j / (cell * w) in grid units
        size = torch.tensor([index.shape[3] * cell, index.shape[2] * cell], dtype=grid.dtype, device=grid.device)
        grid = grid + (torch.rand_like(grid) * 2.0 - 1.0) * (2.0 * jitter / size)
    return sample_at(des_s, grid)


def sample_at(des: Tensor, grid: Tensor) -> Tensor:
    """``des (B, D, h', w')`` read bilinearly at ``grid (B, h, w, 2)`` (``grid_sample`` coordinates, border padding),
    unit length ``(B, D, h, w)``."""
    out = F.grid_sample(loss_dtype(des), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return F.normalize(out, dim=1)


def flow_grid(flow: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """``grid_sample`` coordinates ``(B, h, w, 2)`` of positions ``flow (B, 2, h, w)`` (pixels ``x, y`` of an
    image of ``size = (H, W)``, NaN = none; align_corners=False) and ``(B, 1, h, w)`` whether each is inside it."""
    hgt, wid = size
    x, y = flow[:, 0], flow[:, 1]
    valid = torch.isfinite(x) & torch.isfinite(y) & (x >= -0.5) & (x <= wid - 0.5) & (y >= -0.5) & (y <= hgt - 0.5)
    gx = torch.where(valid, (x + 0.5) / wid * 2.0 - 1.0, torch.zeros_like(x))
    gy = torch.where(valid, (y + 0.5) / hgt * 2.0 - 1.0, torch.zeros_like(y))
    return torch.stack([gx, gy], dim=-1).float(), valid[:, None]


def infonce_per_image(des_s: Tensor, des_t: Tensor, held: Tensor, temperature: float) -> Tensor:
    """Mean over the held cells of ``-log softmax_k(<s_c, t_k> / T)[c]``, ``k`` over the same image's held
    cells: each student descriptor must be nearer its own teacher descriptor than any other keypoint's
    teacher descriptor (what nearest-neighbour matching needs). ``des_* (B, D, h, w)`` unit, ``held (B, 1, h, w)``."""
    losses = []
    for s_b, t_b, m_b in zip(des_s, des_t, held[:, 0]):
        m = m_b.reshape(-1)
        if int(m.sum()) < 2:
            continue
        s = s_b.reshape(s_b.shape[0], -1)[:, m]  # (D, n)
        t = t_b.reshape(t_b.shape[0], -1)[:, m]
        logits = s.t() @ t / temperature  # (n, n)
        losses.append(F.cross_entropy(logits, torch.arange(logits.shape[0], device=logits.device), reduction="sum"))
    if not losses:
        return des_s.sum() * 0.0
    return torch.stack(losses).sum() / held.sum().clamp_min(1)


def infonce_over_batch(des_s: Tensor, des_t: Tensor, held: Tensor, temperature: float, rows: int = 4096) -> Tensor:
    """As :func:`infonce_per_image`, with every held cell of the batch as a negative: mean over the held
    cells of ``-log softmax_k(<s_c, t_k> / T)[c]``, ``k`` over all held cells of all images. The ``(n, n)``
    logits are formed ``rows`` at a time: validation on whole 512² images (16 pairs: up to 131 072 stride-8
    cells) would need ~17 GB for the full matrix, and a session-23 run was killed there (18.7 GB resident
    beside another run); with gradients the chunks are kept for backward anyway."""
    d = des_s.shape[1]
    m = held[:, 0].reshape(-1)
    if int(m.sum()) < 2:
        return des_s.sum() * 0.0
    s = des_s.permute(0, 2, 3, 1).reshape(-1, d)[m]  # (n, D)
    t = des_t.permute(0, 2, 3, 1).reshape(-1, d)[m]
    total = des_s.new_zeros(())
    for i in range(0, s.shape[0], rows):
        logits = s[i:i + rows] @ t.t() / temperature  # (rows, n)
        target = torch.arange(i, i + logits.shape[0], device=logits.device)
        total = total + F.cross_entropy(logits, target, reduction="sum")
    return total / s.shape[0]


def log_odds(k: Tensor, eps: float = 1e-6) -> Tensor:
    """``log(K / (1 - K))`` of scores in [0, 1], clamped to ``[eps, 1 - eps]`` first (eq. 1: ``log softplus(x)``)."""
    k = k.clamp(eps, 1.0 - eps)
    return torch.log(k) - torch.log1p(-k)


def shift_offset(dx: int, dy: int, h: int, w: int, device=None) -> Tensor:
    """A translation by ``(dx, dy)`` pixels of an ``h x w`` image in ``grid_sample`` units ``(2,)``
    (``align_corners=False``: the image spans [-1, 1])."""
    size = torch.tensor([w, h], dtype=torch.float32, device=device)
    return torch.tensor([dx, dy], dtype=torch.float32, device=device) * 2.0 / size


def log_odds_gap(a: Tensor, b: Tensor) -> Tensor:
    """Elementwise ``(logodds a - logodds b)²`` of two score maps, each log-odds clipped to
    ``[LOGODDS_MIN, LOGODDS_MAX]`` (the ``presence="logodds"`` regression of every detection term)."""
    clip = (LOGODDS_MIN, LOGODDS_MAX)
    return (log_odds(a).clamp(*clip) - log_odds(b).clamp(*clip)).pow(2)


def cell_detection_loss(det_s: Tensor, t_max: Tensor, t_idx: Tensor, held: Tensor, cell: int, eps: float = 1e-6,
                        presence: str = "bce", location: str = "score", location_top: float = 1.0) -> Tensor:
    """The cell detection term (module docstring): presence of the cells' maxima (BCE or log-odds
    regression) + location cross-entropy (share of the scores or of the odds).

    ``t_max, t_idx``: the teacher's :func:`cell_peaks`; ``held (B, 1, H/cell, W/cell)``: cells whose
    teacher maximum passes the detection threshold. ``location_top < 1`` keeps the location term to the
    held cells among each image's top ``location_top`` share by ``t_max``: the places extraction keeps."""
    s_cells = F.pixel_unshuffle(det_s, cell)  # (B, cell², h, w)
    s_max = s_cells.amax(dim=1, keepdim=True)
    if presence == "logodds":
        presence_term = log_odds_gap(s_max, t_max).mean()
    else:
        presence_term = binary_cross_entropy(s_max, t_max).mean()
    if location == "odds":
        s_cells = s_cells.clamp(0.0, 1.0 - eps)
        s_cells = s_cells / (1.0 - s_cells)
    share = s_cells.gather(1, t_idx) / s_cells.sum(dim=1, keepdim=True).clamp_min(eps)
    if location_top < 1.0:
        k = max(1, round(location_top * t_max[0].numel()))
        floor = t_max.flatten(1).topk(k, dim=1).values[:, -1]  # (B,): each image's k-th largest cell maximum
        held = held & (t_max >= floor.view(-1, 1, 1, 1))
    held = held.to(share.dtype)
    location_term = -(torch.log(share.clamp_min(eps)) * held).sum() / held.sum().clamp_min(1.0)
    return presence_term + location_term


class DistillLoss(nn.Module):
    """Eq. 13: ``loss(student, teacher, step) -> (total, terms)`` with learned weights ``w1, w2``.

    Args:
        config: :class:`DistillLossConfig` (default: both weights start at 0).
    """

    def __init__(self, config: DistillLossConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else DistillLossConfig()
        self.w1 = nn.Parameter(torch.tensor(float(self.config.w1_init)))
        self.w2 = nn.Parameter(torch.tensor(float(self.config.w2_init)))

    def forward(self, student: Mapping[str, Tensor], teacher: Mapping[str, Tensor], step: int | None = None,
                view: Mapping[str, Tensor] | None = None, pair: Mapping[str, Tensor] | None = None,
                shift: Mapping | None = None) -> tuple[Tensor, dict[str, float]]:
        """Total loss (scalar tensor) and its terms (floats, for logging).

        Args:
            student: ``des (B, D, H/s, W/s)`` unit descriptors, ``det (B, 1, H, W)`` in [0, 1].
            teacher: ``des (B, D, H, W)``, ``det`` and ``qlt (B, 1, H, W)`` in [0, 1]; or, for the cell
                detection target with the peak descriptor target, the teacher's
                :func:`teacher_cell_targets` (``cell_max``, ``cell_index``, ``cell_des``: a teacher bank).
            step: training step; eq. 13 has no schedule, it is accepted for the trainer's common call.
            view: with ``scale_views``, the student's outputs ``des``, ``det`` on its image resized (any size).
            pair: with ``pair_weight``, the student's outputs ``des``, ``det`` on image 2 of a pair bank's entry and
                its ``flow (B, 2, h, w)``: where each cell's teacher peak lands in image 2 (pixels, NaN = none).
            shift: with ``shift_consistency``, the student's outputs ``des``, ``det`` on its images translated by
                whole pixels ``dx``, ``dy`` (ints; content at ``(x, y)`` moved to ``(x + dx, y + dy)``).

        Terms: ``total``, ``descriptor`` (mean squared L2 distance per cell, in [0, 4]),
        ``detection`` (mean BCE per pixel), ``w1``, ``w2``.
        """
        des_s, det_s = unpack_output(student, "student", ("des", "det"))
        with torch.autocast(device_type=det_s.device.type, enabled=False):
            if all(k in teacher for k in CELL_TARGET_KEYS):
                targets = self._given_cell_targets(des_s, det_s, teacher)
            else:
                targets = self._targets(des_s, det_s, teacher)
            descriptor, detection = self._terms(des_s, det_s, *targets)
            w1, w2 = loss_dtype(self.w1), loss_dtype(self.w2)
            total = torch.exp(-w1) * descriptor + 2.0 * torch.exp(-w2) * detection + w1 + w2
            extra = {}
            if self.config.scale_views and view is not None:
                _, target_des, t_max, t_idx, held, cell = targets
                if self.config.scale_target == "student":
                    target_des = sample_at_peaks(des_s, t_idx, cell).detach()
                view_des, view_det = self._view_terms(view, target_des, t_max, t_idx, held, cell)
                view_total = torch.exp(-w1) * view_des
                if self.config.scale_detection:
                    view_total = view_total + 2.0 * torch.exp(-w2) * view_det
                total = total + self.config.scale_weight * view_total
                extra = {"view_descriptor": float(view_des.detach()), "view_detection": float(view_det.detach())}
            if self.config.pair_weight and pair is not None:
                pair_des, pair_det = self._pair_terms(pair, des_s, targets)
                pair_total = torch.exp(-w1) * pair_des
                if self.config.pair_detection:
                    pair_total = pair_total + 2.0 * torch.exp(-w2) * pair_det
                total = total + self.config.pair_weight * pair_total
                extra["pair_descriptor"] = float(pair_des.detach())
                extra["pair_detection"] = float(pair_det.detach())
            if self.config.shift_consistency and shift is not None:
                shift_des, shift_det = self._shift_terms(shift, det_s, targets)
                shift_total = torch.exp(-w1) * shift_des + 2.0 * torch.exp(-w2) * shift_det
                if self.config.shift_dense:
                    dense = self._shift_dense_term(shift, des_s, targets)
                    shift_total = shift_total + self.config.shift_dense * torch.exp(-w1) * dense
                    extra["shift_dense"] = float(dense.detach())
                total = total + self.config.shift_consistency * shift_total
                extra["shift_descriptor"] = float(shift_des.detach())
                extra["shift_detection"] = float(shift_det.detach())

        terms = {
            "total": float(total.detach()),
            "descriptor": float(descriptor.detach()),
            "detection": float(detection.detach()),
            "w1": float(self.w1.detach()),
            "w2": float(self.w2.detach()),
            **extra,
        }
        return total, terms

    def _shift_terms(self, shift: Mapping, det_s: Tensor, targets: tuple) -> tuple[Tensor, Tensor]:
        """The shift-consistency terms (module docstring, "Shift consistency")."""
        _, target_des, _, t_idx, held, cell = targets
        des_v, det_v = unpack_output(shift, "shift", ("des", "det"))
        dx, dy = int(shift["dx"]), int(shift["dy"])
        h, w = det_s.shape[2:]
        n = self.config.shift_consistency_px
        if max(abs(dx), abs(dy)) > n or min(h, w) <= 2 * (n + 1) or tuple(det_v.shape) != tuple(det_s.shape):
            raise ValueError(f"shift view: a translation of ({dx}, {dy}) px needs |dx|, |dy| <= shift_consistency_px = {n}, "
                             f"a map of the student's size {tuple(det_s.shape)} (got {tuple(det_v.shape)}) and sides "
                             f"above {2 * (n + 1)} px")
        offset = shift_offset(dx, dy, h, w, det_s.device)
        grid = peak_grid(t_idx, cell, offset)
        inside = ((grid.abs() <= 1.0).all(dim=-1))[:, None]
        descriptor = infonce_per_image(sample_at(des_v, grid), target_des, held & inside, self.config.temperature)
        # the view's map at (x + dx, y + dy) against the student's own (detached) at (x, y), away from the edges the
        # translation replicates
        m = self.config.shift_consistency_px + 1
        y0, y1, x0, x1 = m, h - m, m, w - m
        mine = loss_dtype(det_s[:, :, y0:y1, x0:x1]).detach()
        moved = loss_dtype(det_v[:, :, y0 + dy:y1 + dy, x0 + dx:x1 + dx])
        detection = log_odds_gap(moved, mine).mean()
        return descriptor, detection

    def _shift_dense_term(self, shift: Mapping, des_s: Tensor, targets: tuple) -> Tensor:
        """``L_dense`` (module docstring, "Shift consistency"): ``1 - <δ_v(p + d), sg δ(p)>`` averaged over a
        lattice of places ``p`` every ``shift_dense_step`` px (random phase per step) in the held cells, away
        from the edges the translation replicates."""
        held, cell = targets[4], targets[5]
        des_v = unpack_output(shift, "shift", ("des",))[0]
        dx, dy = int(shift["dx"]), int(shift["dy"])
        h, w = held.shape[2] * cell, held.shape[3] * cell
        m, step = self.config.shift_consistency_px + 1, self.config.shift_dense_step
        y0, x0 = (m + torch.randint(0, step, (2,))).tolist()
        ys = torch.arange(y0, h - m, step, device=des_s.device)
        xs = torch.arange(x0, w - m, step, device=des_s.device)
        gy, gx = torch.meshgrid((ys.float() + 0.5) * 2.0 / h - 1.0, (xs.float() + 0.5) * 2.0 / w - 1.0, indexing="ij")
        grid = torch.stack([gx, gy], dim=-1).unsqueeze(0).expand(des_s.shape[0], -1, -1, -1)  # (B, ny, nx, 2)
        mine = sample_at(des_s, grid).detach()  # (B, D, ny, nx)
        moved = sample_at(des_v, grid + shift_offset(dx, dy, h, w, grid.device).view(1, 1, 1, 2))
        used = held[:, :, torch.div(ys, cell, rounding_mode="floor")][:, :, :, torch.div(xs, cell, rounding_mode="floor")]
        used = used.to(mine.dtype)
        gap = 1.0 - (mine * moved).sum(dim=1, keepdim=True)
        return (gap * used).sum() / used.sum().clamp_min(1.0)

    def _pair_terms(self, pair: Mapping[str, Tensor], des_s: Tensor, targets: tuple) -> tuple[Tensor, Tensor]:
        """``L_pair``'s descriptor and detection terms on image 2 (module docstring, "Pair views")."""
        _, target_des, t_max, t_idx, held, cell = targets
        des_2, det_2 = unpack_output(pair, "pair", ("des", "det"))
        grid, valid = flow_grid(pair["flow"].to(des_2.device), tuple(det_2.shape[2:]))
        at_2 = sample_at(des_2, grid)
        used = held & valid
        t = self.config.temperature
        descriptor = at_2.sum() * 0.0
        if self.config.pair_target in ("teacher", "both"):
            descriptor = descriptor + infonce_per_image(at_2, target_des, used, t)
        if self.config.pair_target in ("student", "both"):
            descriptor = descriptor + infonce_per_image(at_2, sample_at_peaks(des_s, t_idx, cell), used, t)
        near = F.max_pool2d(loss_dtype(det_2), 3, stride=1, padding=1)
        k = F.grid_sample(near, grid, mode="bilinear", padding_mode="border", align_corners=False)
        detection = (log_odds_gap(k, t_max) * used).sum() / used.sum().clamp_min(1)
        return descriptor, detection

    def _view_terms(self, view: Mapping[str, Tensor], target_des, t_max, t_idx, held, cell
                    ) -> tuple[Tensor, Tensor]:
        """``L_scale``'s descriptor and detection terms on the rescaled view (module docstring)."""
        des_v, det_v = unpack_output(view, "view", ("des", "det"))
        offset = view.get("offset")  # (2,) grid units, with shift_views
        descriptor = infonce_per_image(sample_at_peaks(des_v, t_idx, cell, self.config.descriptor_jitter, offset),
                                       target_des, held, self.config.temperature)
        near = F.max_pool2d(loss_dtype(det_v), 3, stride=1, padding=1)
        k = F.grid_sample(near, peak_grid(t_idx, cell, offset), mode="bilinear", padding_mode="border",
                          align_corners=False)
        detection = log_odds_gap(k, t_max).mean()
        return descriptor, detection

    def _targets(self, des_s: Tensor, det_s: Tensor, teacher: Mapping[str, Tensor]) -> tuple:
        """``(target_det, target_des, t_max, t_idx, held, cell)`` from the teacher's maps (the cell
        entries None where the configuration needs no cells)."""
        des_t, det_t, qlt_t = unpack_output(teacher, "teacher", ("des", "det", "qlt"))
        if det_s.shape != det_t.shape:
            raise ValueError(f"student['det'] {tuple(det_s.shape)} and teacher['det'] {tuple(det_t.shape)} differ: "
                             f"both must be (B, 1, H, W) of the same image")
        if des_s.shape[:2] != des_t.shape[:2]:
            raise ValueError(f"student['des'] {tuple(des_s.shape)} and teacher['des'] {tuple(des_t.shape)} differ "
                             f"in batch or descriptor size")
        target_det = (det_t * qlt_t).detach()
        cfg = self.config
        cell = det_s.shape[2] // des_s.shape[2] if des_s.shape[2] else 1
        if cfg.cell:
            cell = cfg.cell
        t_max = t_idx = held = None
        if cfg.detection_target == "cell" or cfg.descriptor_target == "peak" or cfg.descriptor_cells == "held":
            h, w = det_s.shape[2:]
            fits = (h // cell, w // cell) == tuple(des_s.shape[2:]) or (cfg.descriptor_sampling == "bilinear"
                                                                         and cfg.descriptor_target == "peak")
            if cell < 1 or h % cell or w % cell or not fits:
                raise ValueError(f"cell targets need an input that is a whole number of the student's cells: "
                                 f"student des {tuple(des_s.shape)}, det {tuple(det_s.shape)}")
            t_max, t_idx = cell_peaks(target_det, cell)
            held = t_max >= DETECTION_THRESHOLD
        if cfg.descriptor_target == "peak":
            if des_t.shape[2:] != det_t.shape[2:]:
                raise ValueError(f"cell targets need a stride-1 teacher for the peak descriptor: teacher des "
                                 f"{tuple(des_t.shape)}, det {tuple(det_t.shape)}")
            target_des = gather_at_peaks(des_t.detach(), t_idx, cell)
        else:
            target_des = pool_teacher_descriptors(des_t.detach(), tuple(des_s.shape[2:]))
        return target_det, target_des, t_max, t_idx, held, cell

    def _given_cell_targets(self, des_s: Tensor, det_s: Tensor, teacher: Mapping[str, Tensor]) -> tuple:
        """The same tuple from a teacher's :func:`teacher_cell_targets` (no pixel target)."""
        cfg = self.config
        if cfg.detection_target != "cell" or cfg.descriptor_target != "peak":
            raise ValueError("teacher cell targets (cell_max, cell_index, cell_des) serve only "
                             "detection_target='cell' with descriptor_target='peak', got "
                             f"{cfg.detection_target!r} / {cfg.descriptor_target!r}")
        t_max, t_idx, t_des = (teacher[k] for k in CELL_TARGET_KEYS)
        b, _, h, w = t_max.shape  # the cells; the student's descriptor map may be finer (LAFE ``fine``)
        hd, wd = des_s.shape[2:]
        if (tuple(t_idx.shape) != (b, 1, h, w) or tuple(t_des.shape) != (b, des_s.shape[1], h, w)
                or des_s.shape[0] != b or hd % h or wd % w or hd // h != wd // w):
            raise ValueError(f"teacher cell targets {tuple(t_max.shape)}, {tuple(t_idx.shape)}, {tuple(t_des.shape)} "
                             f"do not fit the student's descriptor map {tuple(des_s.shape)}")
        if (hd, wd) != (h, w) and cfg.descriptor_sampling != "bilinear":
            raise ValueError(f"a student descriptor map {tuple(des_s.shape)} finer than its {h}x{w} cells is read at "
                             f"the peaks: loss.config.descriptor_sampling must be 'bilinear'")
        cell = det_s.shape[2] // h if h else 1
        if cell < 1 or det_s.shape[2:] != (h * cell, w * cell):
            raise ValueError(f"student det {tuple(det_s.shape)} is not a whole number of its {h}x{w} cells")
        t_max = loss_dtype(t_max)
        return None, F.normalize(loss_dtype(t_des), dim=1), t_max, t_idx.long(), t_max >= DETECTION_THRESHOLD, cell

    def _terms(self, des_s, det_s, target_det, target_des, t_max, t_idx, held, cell) -> tuple[Tensor, Tensor]:
        """The descriptor and detection terms of eq. 13 (or of the options above)."""
        cfg = self.config
        if cfg.descriptor_sampling == "bilinear":
            student_des = sample_at_peaks(des_s, t_idx, cell, cfg.descriptor_jitter)
        else:
            student_des = loss_dtype(des_s)
        if cfg.descriptor_loss == "infonce":
            contrast = infonce_over_batch if cfg.descriptor_negatives == "batch" else infonce_per_image
            descriptor = contrast(student_des, target_des, held, cfg.temperature)
        elif cfg.descriptor_cells == "held":
            weight = held.to(student_des.dtype)
            descriptor = ((student_des - target_des).pow(2).sum(1, keepdim=True) * weight).sum() / weight.sum().clamp_min(1)
        else:
            descriptor = (student_des - target_des).pow(2).sum(1).mean()
        if cfg.detection_target == "cell":
            detection = cell_detection_loss(det_s, t_max, t_idx, held, cell, presence=cfg.presence,
                                            location=cfg.location, location_top=cfg.location_top)
        else:
            detection = binary_cross_entropy(det_s, target_det).mean()
        return descriptor, detection


def teacher_cell_targets(teacher: Mapping[str, Tensor], cell: int) -> dict[str, Tensor]:
    """What the cell detection target and the peak descriptor target read of a teacher's maps, per
    ``cell x cell`` cell: ``cell_max (B, 1, H/cell, W/cell)`` the maximum of det * qlt, ``cell_index``
    (same shape, int64) its position in the cell (row-major), ``cell_des (B, D, H/cell, W/cell)`` the
    unit descriptor there. 1/64 of the maps at cell 8, so a teacher bank can store them."""
    des_t, det_t, qlt_t = unpack_output(teacher, "teacher", ("des", "det", "qlt"))
    if des_t.shape[2:] != det_t.shape[2:] or det_t.shape[2] % cell or det_t.shape[3] % cell:
        raise ValueError(f"teacher cell targets need stride-1 maps of whole {cell}x{cell} cells: des "
                         f"{tuple(des_t.shape)}, det {tuple(det_t.shape)}")
    t_max, t_idx = cell_peaks((det_t * qlt_t).float(), cell)
    return {"cell_max": t_max, "cell_index": t_idx, "cell_des": gather_at_peaks(des_t, t_idx, cell)}


def binary_cross_entropy(p: Tensor, target: Tensor, eps: float = 1e-6) -> Tensor:
    """Elementwise ``-(t log p + (1 - t) log(1 - p))`` with soft targets; ``p`` clamped to ``[eps, 1 - eps]``.

    Written out (not ``F.binary_cross_entropy``) so it also runs inside autocast regions.
    """
    p = p.clamp(eps, 1.0 - eps)
    return -(target * torch.log(p) + (1.0 - target) * torch.log1p(-p))
