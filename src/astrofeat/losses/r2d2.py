"""R2D2 loss for HAFE-R2D2 (sec. III-A-2, eq. 2-6).

    L_R2D2 = L_APκ + a L_cosim + b L_peaky,   a = 2 (1 - β) α,   b = 2 β α          (2), (3)

Each term ranges over [-1, 0]: the constant 1 of the original R2D2 terms is dropped.

* ``L_cosim`` (eq. 4): the repeatability of image 1 and image 2's repeatability warped into image 1
  by the flow are cut into overlapping ``n_rep x n_rep`` patches (stride ``n_rep // 2``, as R2D2);
  minus the mean cosine similarity of corresponding patches. Image-1 pixels without a
  correspondence take image 2's bottom-right repeatability value, as in the original R2D2.
* ``L_peaky`` (eq. 5): minus the mean of ``max - mean`` over every ``n_rep x n_rep`` window lying
  inside the map (stride 1, no padding), for image 1 and image 2 alike.
* ``L_APκ`` (eq. 6): ``-mean_q [AP(q) R_q + κ (1 - R_q)]`` with ``R_q`` image 1's reliability at
  the query and AP the quantised AP of :mod:`astrofeat.losses.ap`; κ grows linearly from 0 to its
  final value over ``kappa_warmup_steps``.

Sampling for ``L_APκ`` (sec. III-A-2, last paragraph), per batch:
* queries: ``round(query_ratio * n)`` pixels drawn uniformly without replacement among the ``n``
  pixels of each image 1 whose flow lands inside image 2;
* positive: the most similar image-2 descriptor within ``r_pos`` px (``|d| <= r_pos``) of the
  query's true location (the flow rounded to the nearest pixel), allowing for flow error;
* hard negatives: every image-2 pixel on the ring ``r_neg <= |d| < r_neg + neg_ring_width`` around
  the true location (off-image pixels take no part);
* distractors: ``round(distractor_ratio * B H W)`` pixels drawn uniformly from all second images
  of the batch; for each query those in its own image 2 closer than ``r_neg`` to the true location
  take no part.

Memory and work: a query's list has ``M = 1 + K_ring + N_d`` entries. For the paper's training
batch (8 pairs of 224², D = 128, full flow) there are Q = 6272 queries, N_d = 6272 distractors and
K_ring = 120 (r_neg = 19, width 1), so Q x M ~ 40 M similarities (160 MB in float32 if stored, and
several times that for the autograd of a histogram AP). None of it is stored: with one positive per
query the quantised AP needs only two cumulative bin counts per query (:mod:`astrofeat.losses.ap`),
the distractor counts are computed from the matrix product in cache-sized chunks and recomputed in
the backward pass, and the positive/ring similarities are gathered in chunks by
:func:`~astrofeat.losses.common.gathered_cosine`, which keeps only its inputs. What remains are the
sampled descriptors (Q x D and N_d x D, 3.2 MB each), Q x 125 ring similarities, the pairs'
own-distractor blocks (Q x N_d / B in all, 20 MB) and the full-size gradient buffers of the descriptor
maps (205 MB each at this size). Measured numbers are in docs/losses.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from astrofeat.losses.ap import APLoss
from astrofeat.losses.common import (check_flow, check_stride1, flow_targets, gathered_cosine, loss_dtype,
                                     ring_offsets, unpack_output)


@dataclass
class R2D2LossConfig:
    """Weights and sampling of the R2D2 loss; defaults are Table 5's optimised values."""

    alpha: float = 0.10  # repeatability weight α of eq. 3
    beta: float = 0.50  # peakiness share β of eq. 3
    kappa: float = 0.596  # AP threshold κ of eq. 6 (final value)
    kappa_warmup_steps: int = 1500  # κ rises linearly from 0 over this many steps (0: no warm-up)
    n_rep: int = 21  # patch / window size of eq. 4 and 5
    r_pos: int = 1  # positive search radius, px
    r_neg: int = 19  # radius of the hard-negative ring and of the distractor exclusion disc, px
    neg_ring_width: int = 1  # hard negatives at r_neg <= |d| < r_neg + neg_ring_width
    query_ratio: float = 1 / 64  # queries per valid image-1 pixel
    distractor_ratio: float = 1 / 64  # distractors per image-2 pixel of the batch
    nq: int = 20  # AP quantisation bins
    ap_chunk_elements: int = 524_288  # distractor similarities per chunk (speed/memory, not results)

    def __post_init__(self) -> None:
        checks = [
            (self.alpha > 0, "alpha must be > 0"),
            (0.0 <= self.beta <= 1.0, "beta must be in [0, 1]"),
            (0.0 <= self.kappa <= 1.0, "kappa must be in [0, 1]"),
            (self.kappa_warmup_steps >= 0, "kappa_warmup_steps must be >= 0"),
            (self.n_rep >= 2, "n_rep must be >= 2"),
            (0 <= self.r_pos < self.r_neg, "need 0 <= r_pos < r_neg"),
            (self.neg_ring_width >= 1, "neg_ring_width must be >= 1"),
            (0.0 < self.query_ratio <= 1.0, "query_ratio must be in (0, 1]"),
            (0.0 < self.distractor_ratio <= 1.0, "distractor_ratio must be in (0, 1]"),
            (self.nq >= 2, "nq must be >= 2"),
            (self.ap_chunk_elements >= 1, "ap_chunk_elements must be >= 1"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"R2D2LossConfig: {msg} (got {self})")

    @property
    def a(self) -> float:
        """Weight of L_cosim, eq. 3."""
        return 2.0 * (1.0 - self.beta) * self.alpha

    @property
    def b(self) -> float:
        """Weight of L_peaky, eq. 3."""
        return 2.0 * self.beta * self.alpha

    def kappa_at(self, step: int) -> float:
        """κ at training step ``step``: linear warm-up from 0 to ``kappa``."""
        if self.kappa_warmup_steps == 0:
            return self.kappa
        return self.kappa * min(1.0, max(0, step) / self.kappa_warmup_steps)


def warp_repeatability(rep2: Tensor, aflow: Tensor) -> Tensor:
    """Image 2's repeatability seen from image 1: ``s'`` of eq. 4.

    Args:
        rep2: ``(B, 1, H2, W2)`` repeatability of image 2.
        aflow: ``(B, H, W, 2)`` position in image 2 of each image-1 pixel, NaN where none.

    Returns:
        ``(B, 1, H, W)``: ``rep2`` sampled bilinearly at the flow (pixel centres at integers); pixels
        without a correspondence (NaN or off image 2) take ``rep2``'s bottom-right value (R2D2).
    """
    _, _, h2, w2 = rep2.shape
    x, y = aflow[..., 0], aflow[..., 1]
    valid = torch.isfinite(aflow).all(-1) & (x >= -0.5) & (x <= w2 - 0.5) & (y >= -0.5) & (y <= h2 - 0.5)
    gx = torch.where(valid, 2.0 * x / max(w2 - 1, 1) - 1.0, torch.ones_like(x))  # (1, 1): bottom-right
    gy = torch.where(valid, 2.0 * y / max(h2 - 1, 1) - 1.0, torch.ones_like(y))
    grid = torch.stack((gx, gy), dim=-1).to(rep2.dtype)
    return F.grid_sample(rep2, grid, mode="bilinear", padding_mode="border", align_corners=True)


def cosim_loss(rep1: Tensor, rep2_warped: Tensor, n_rep: int) -> Tensor:
    """Eq. 4: minus the mean cosine similarity of overlapping ``n_rep x n_rep`` patches.

    Args:
        rep1: ``(B, 1, H, W)`` repeatability of image 1 (``s_p``).
        rep2_warped: ``(B, 1, H, W)`` image 2's repeatability warped to image 1 (``s'_p``).
        n_rep: patch size; patches overlap by half (stride ``n_rep // 2``).

    Returns:
        scalar in [-1, 0] (repeatability is non-negative); -1 when every patch pair is proportional.
    """
    h, w = rep1.shape[2:]
    if h < n_rep or w < n_rep:
        raise ValueError(f"cosim_loss: maps of {h}x{w} px are smaller than the patch size n_rep={n_rep}")
    stride = max(1, n_rep // 2)
    s = F.unfold(rep1, n_rep, stride=stride)  # (B, n_rep², L)
    s2 = F.unfold(rep2_warped, n_rep, stride=stride)
    cos = (F.normalize(s, dim=1, eps=1e-8) * F.normalize(s2, dim=1, eps=1e-8)).sum(1)
    return -cos.mean()


def peaky_loss(rep: Tensor, n_rep: int) -> Tensor:
    """Eq. 5 for one set of maps: minus the mean of ``max - mean`` over sliding ``n_rep`` windows.

    Args:
        rep: ``(B, 1, H, W)`` repeatability in [0, 1].
        n_rep: window size; windows lie fully inside the map (stride 1, no padding).

    Returns:
        scalar in [-1, 0]: 0 for a constant map, ``-(1 - 1/n_rep²)`` when every window holds one 1 among 0s.
    """
    h, w = rep.shape[2:]
    if h < n_rep or w < n_rep:
        raise ValueError(f"peaky_loss: maps of {h}x{w} px are smaller than the window size n_rep={n_rep}")
    # both window statistics are separable: rows then columns costs O(2 n_rep), not O(n_rep²), per pixel
    window_max = F.max_pool2d(F.max_pool2d(rep, (1, n_rep), stride=1), (n_rep, 1), stride=1)
    window_mean = F.avg_pool2d(F.avg_pool2d(rep, (1, n_rep), stride=1), (n_rep, 1), stride=1)
    return -(window_max - window_mean).mean()


@dataclass
class APSamples:
    """Queries and distractors drawn for one batch (see the module docstring)."""

    q_b: Tensor  # (Q,) long, pair index (sorted)
    q_yx1: Tensor  # (Q, 2) long, query pixel in image 1
    q_xy2: Tensor  # (Q, 2) long, true location in image 2 (rounded)
    d_b: Tensor  # (N_d,) long, pair index (sorted)
    d_xy: Tensor  # (N_d, 2) long, distractor pixel in image 2


def sample_queries(valid: Tensor, xy2: Tensor, height2: int, width2: int, query_ratio: float,
                   distractor_ratio: float, generator: torch.Generator | None = None) -> APSamples:
    """Draw the queries and distractors of ``L_APκ``.

    Args:
        valid: ``(B, H, W)`` bool, image-1 pixels with a correspondence inside image 2.
        xy2: ``(B, H, W, 2)`` long, their rounded position in image 2.
        height2, width2: image 2's size.
        query_ratio, distractor_ratio: see :class:`R2D2LossConfig`.
        generator: random source; its device is used to draw, results are moved to ``valid``'s device.
    """
    dev = valid.device
    gdev = generator.device if generator is not None else dev
    bsz, h, w = valid.shape
    flat = valid.reshape(bsz, h * w)
    n_q = torch.round(flat.sum(1).to(torch.float64) * query_ratio).long()  # (B,)
    keys = torch.rand(bsz, h * w, generator=generator, device=gdev).to(dev)
    keys = keys.masked_fill(~flat, 2.0)  # invalid pixels sort last
    order = keys.argsort(dim=1)
    take = torch.arange(h * w, device=dev)[None, :] < n_q[:, None]
    q_b, rank = take.nonzero(as_tuple=True)
    pix = order[q_b, rank]
    q_yx1 = torch.stack((pix // w, pix % w), dim=1)
    q_xy2 = xy2[q_b, q_yx1[:, 0], q_yx1[:, 1]]

    n_all = bsz * height2 * width2
    n_d = int(round(n_all * distractor_ratio))
    d = torch.randperm(n_all, generator=generator, device=gdev)[:n_d].to(dev).sort().values  # sorted by pair
    d_b = d // (height2 * width2)
    rest = d % (height2 * width2)
    d_xy = torch.stack((rest % width2, rest // width2), dim=1)
    return APSamples(q_b=q_b, q_yx1=q_yx1, q_xy2=q_xy2, d_b=d_b, d_xy=d_xy)


class R2D2Loss(nn.Module):
    """Eq. 2-6: ``loss(out1, out2, aflow, step) -> (total, terms)``.

    Args:
        config: :class:`R2D2LossConfig` (default: Table 5).
    """

    def __init__(self, config: R2D2LossConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else R2D2LossConfig()
        c = self.config
        self.ap = APLoss(nq=c.nq, min=0.0, max=1.0)
        self.register_buffer("pos_offsets", ring_offsets(0, c.r_pos, outer_inclusive=True), persistent=False)
        self.register_buffer("neg_offsets", ring_offsets(c.r_neg, c.r_neg + c.neg_ring_width, outer_inclusive=False),
                             persistent=False)

    def forward(self, out1: Mapping[str, Tensor], out2: Mapping[str, Tensor], aflow: Tensor, step: int,
                generator: torch.Generator | None = None) -> tuple[Tensor, dict[str, float]]:
        """Total loss (scalar tensor) and its terms (floats, for logging).

        Args:
            out1, out2: network outputs for images 1 and 2: ``des (B, D, H, W)`` (stride 1),
                ``det`` (repeatability) and ``qlt`` (reliability) ``(B, 1, H, W)``.
            aflow: ``(B, H, W, 2)`` float, position in image 2 of each image-1 pixel, NaN where none.
            step: training step, for the κ warm-up.
            generator: random source for query and distractor sampling.
        """
        c = self.config
        des1, det1, qlt1 = unpack_output(out1, "out1")
        des2, det2, qlt2 = unpack_output(out2, "out2")
        check_stride1(des1, det1, "out1", "R2D2Loss")
        check_stride1(des2, det2, "out2", "R2D2Loss")
        aflow = check_flow(aflow, det1)
        if det2.shape[0] != det1.shape[0] or des1.shape[1] != des2.shape[1]:
            raise ValueError(f"out2: batch/descriptor size {tuple(des2.shape)} does not match out1 {tuple(des1.shape)}")

        with torch.autocast(device_type=det1.device.type, enabled=False):
            l_cosim = cosim_loss(det1, warp_repeatability(det2, aflow), c.n_rep)
            l_peaky = 0.5 * (peaky_loss(det1, c.n_rep) + peaky_loss(det2, c.n_rep))
            kappa = c.kappa_at(step)
            l_ap, ap_mean, rel_mean, n_q, n_d = self.ap_kappa_loss(des1, qlt1, des2, aflow, kappa, generator)
            total = l_ap + c.a * l_cosim + c.b * l_peaky

        terms = {
            "total": float(total.detach()),
            "ap_kappa": float(l_ap.detach()),
            "cosim": float(l_cosim.detach()),
            "peaky": float(l_peaky.detach()),
            "ap": ap_mean,
            "reliability": rel_mean,
            "kappa": kappa,
            "n_queries": float(n_q),
            "n_distractors": float(n_d),
        }
        return total, terms

    def ap_kappa_loss(self, des1: Tensor, qlt1: Tensor, des2: Tensor, aflow: Tensor, kappa: float,
                      generator: torch.Generator | None = None) -> tuple[Tensor, float, float, int, int]:
        """Eq. 6 with its sampling. Returns ``(L_APκ, mean AP, mean R_q, #queries, #distractors)``."""
        bsz, dim, h2, w2 = des2.shape
        xy2, valid = flow_targets(aflow, h2, w2)
        s = sample_queries(valid, xy2, h2, w2, self.config.query_ratio, self.config.distractor_ratio, generator)
        n_q, n_d = int(s.q_b.numel()), int(s.d_b.numel())
        if n_q == 0:
            # no correspondence in the whole batch: the term is 0 but stays in the graph
            return des1.sum() * 0.0, 0.0, 0.0, 0, n_d

        # descriptors are normalised at the sampled points only (a no-op for contract-conforming maps)
        q_des = F.normalize(loss_dtype(des1[s.q_b, :, s.q_yx1[:, 0], s.q_yx1[:, 1]]), dim=-1)  # (Q, D)
        q_rel = qlt1[s.q_b, 0, s.q_yx1[:, 0], s.q_yx1[:, 1]]  # (Q,)
        table2 = des2.permute(0, 2, 3, 1).reshape(-1, dim)  # a view when des2 is channels_last
        d_flat = (s.d_b * h2 + s.d_xy[:, 1]) * w2 + s.d_xy[:, 0]
        d_des = F.normalize(loss_dtype(table2[d_flat]), dim=-1)  # (N_d, D)

        # positive candidates and the hard-negative ring around each true location
        offsets = torch.cat((self.pos_offsets, self.neg_offsets))
        xy = s.q_xy2[:, None, :] + offsets[None, :, :]  # (Q, P + K, 2)
        inside = (xy[..., 0] >= 0) & (xy[..., 0] < w2) & (xy[..., 1] >= 0) & (xy[..., 1] < h2)
        flat = (s.q_b[:, None] * h2 + xy[..., 1].clamp(0, h2 - 1)) * w2 + xy[..., 0].clamp(0, w2 - 1)
        ring_sim = gathered_cosine(q_des, table2, flat)
        n_pos = self.pos_offsets.shape[0]
        pos_sim = ring_sim[:, :n_pos].masked_fill(~inside[:, :n_pos], -2.0).max(dim=1).values  # centre is inside
        neg_sim, neg_valid = ring_sim[:, n_pos:], inside[:, n_pos:]

        # AP of one positive per query from two cumulative bin counts of its negatives (APLoss)
        lower, share = self.ap.positive_bins(pos_sim)
        counts = self.ap.cumulative_counts(neg_sim, lower, neg_valid)
        counts = counts + self.ap.counts_from_product(q_des, d_des, lower, self.config.ap_chunk_elements)
        # a pair's own distractors inside the r_neg disc are not negatives: take them back out, pair by
        # pair (queries and distractors are both sorted by pair)
        q_bounds = torch.searchsorted(s.q_b, torch.arange(bsz + 1, device=s.q_b.device)).tolist()
        d_bounds = torch.searchsorted(s.d_b, torch.arange(bsz + 1, device=s.d_b.device)).tolist()
        near_counts = []
        for b in range(bsz):
            qs, ds = slice(q_bounds[b], q_bounds[b + 1]), slice(d_bounds[b], d_bounds[b + 1])
            d2 = ((s.d_xy[ds][None, :, :] - s.q_xy2[qs][:, None, :]) ** 2).sum(-1)
            near = d2 < self.config.r_neg ** 2
            near_counts.append(self.ap.cumulative_counts(q_des[qs] @ d_des[ds].T, lower[qs], near))
        counts = counts - torch.cat(near_counts)
        ap = self.ap.ap_from_counts(share, counts)
        loss = -(ap * q_rel + kappa * (1.0 - q_rel)).mean()
        return loss, float(ap.detach().mean()), float(q_rel.detach().mean()), n_q, n_d
