"""Differentiable average precision by quantising similarities into bins (eq. 6's AP(q)).

He, Lu, Sclaroff, *Local descriptors optimized for average precision*, CVPR 2018; the same
quantised AP is R2D2's listwise descriptor loss. Exact AP ranks the database by similarity and
averages the precision at each positive; ranking is not differentiable, so each similarity is
instead spread over ``nq`` bins with a triangular kernel and AP is computed from the soft bin counts:

    bin centres  c_k = max - k * Δ,  k = 0 .. nq-1,  Δ = (max - min) / (nq - 1)   (descending)
    δ_k(s)       = max(0, 1 - |s - c_k| / Δ), the first bin open above (s >= max counts fully in k = 0)
                   and the last open below (s <= min counts fully in k = nq-1), so Σ_k δ_k(s) = 1
    n⁺_k = Σ_j y_j δ_k(s_j),   n_k = Σ_j δ_k(s_j)
    AP   = Σ_k  [Σ_{k' <= k} n⁺_k' / Σ_{k' <= k} n_k']  ·  n⁺_k / N⁺

Every similarity touches at most two adjacent bins, so the soft counts are built by scattering two
weights per entry: memory is O(Q·M), never O(Q·M·nq). When all similarities sit on bin centres and
no positive shares a bin with a negative, the quantised AP equals the exact AP.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn


class APLoss(nn.Module):
    """Quantised, differentiable AP of each query's ranked list (He et al. 2018).

    It returns AP (higher is better), not a loss: R2D2's eq. 6 uses ``AP(q)`` directly.

    Args:
        nq: number of quantisation bins (>= 2).
        min: similarity at the lowest bin centre; anything below counts fully in the lowest bin.
        max: similarity at the highest bin centre; anything above counts fully in the highest bin.
    """

    def __init__(self, nq: int = 20, min: float = 0.0, max: float = 1.0) -> None:  # noqa: A002 (paper's names)
        super().__init__()
        if int(nq) != nq or nq < 2:
            raise ValueError(f"APLoss: nq must be an integer >= 2, got {nq!r}")
        if not max > min:
            raise ValueError(f"APLoss: max ({max}) must be greater than min ({min})")
        self.nq = int(nq)
        self.min_sim = float(min)
        self.max_sim = float(max)
        self.delta = (self.max_sim - self.min_sim) / (self.nq - 1)

    def extra_repr(self) -> str:
        return f"nq={self.nq}, min={self.min_sim}, max={self.max_sim}"

    def bin_counts(self, sim: Tensor, weight: Tensor) -> Tensor:
        """Soft bin counts ``Σ_j weight_j δ_k(sim_j)``: ``sim, weight (Q, M)`` -> ``(Q, nq)``, bin 0 highest."""
        # position on the descending bin axis, clamped: the end bins are open-ended
        t = ((self.max_sim - sim) / self.delta).clamp(0.0, self.nq - 1)
        lower = t.detach().floor().clamp(max=self.nq - 2)  # so that lower + 1 is always a bin
        frac = t - lower  # share going to bin lower + 1, in [0, 1]
        idx = lower.long()
        counts = sim.new_zeros(sim.shape[0], self.nq)
        counts = counts.scatter_add(1, idx, weight * (1.0 - frac))
        return counts.scatter_add(1, idx + 1, weight * frac)

    def forward(self, sim: Tensor, labels: Tensor, valid: Tensor | None = None) -> Tensor:
        """AP of each query.

        Args:
            sim: ``(Q, M)`` similarities (cosine) of each query to its ``M`` database entries.
            labels: ``(Q, M)`` 1 for a positive, 0 for a negative (bool or float).
            valid: optional ``(Q, M)`` bool; entries that are False take no part (padding).

        Returns:
            ``(Q,)`` quantised AP in [0, 1]; 0 for a query without any (valid) positive.
        """
        if sim.ndim != 2:
            raise ValueError(f"APLoss: sim must be (Q, M), got shape {tuple(sim.shape)}")
        if labels.shape != sim.shape:
            raise ValueError(f"APLoss: labels shape {tuple(labels.shape)} != sim shape {tuple(sim.shape)}")
        weight = torch.ones_like(sim) if valid is None else valid.to(sim.dtype)
        if weight.shape != sim.shape:
            raise ValueError(f"APLoss: valid shape {tuple(weight.shape)} != sim shape {tuple(sim.shape)}")
        pos_weight = weight * labels.to(sim.dtype)
        n_pos = self.bin_counts(sim, pos_weight)  # (Q, nq)
        n_all = self.bin_counts(sim, weight)
        precision = n_pos.cumsum(1) / n_all.cumsum(1).clamp_min(1e-12)
        total_pos = pos_weight.sum(1, keepdim=True)
        recall_step = n_pos / total_pos.clamp_min(1e-12)
        return (precision * recall_step).sum(1)

    # --- one positive per query (R2D2's case): the same AP without building bin histograms ---------
    #
    # The share of bins 0..k taken by a similarity at bin position t is the ramp clamp(k + 1 - t, 0, 1)
    # (the running sum of the triangular kernel). A single positive at t_p = l + f (l = its lower bin)
    # lies in bins l and l+1 with weights 1 - f and f, so only two cumulative counts are needed:
    #     AP = (1 - f)² / C_l + f / C_{l+1},   C_k = Σ_j ramp(k + 1 - t_j) over all entries j.
    # With u_j = l + 1 - t_j = s_j / Δ + (l + 1 - max / Δ), linear in s_j (so a matrix product can
    # produce it directly): C_l = Σ clamp(u, 0, 1) and C_{l+1} = Σ [clamp(u, -1, 0) + 1]; the lowest
    # bin is open below, so for l = nq - 2, C_{l+1} counts every entry. This is exactly ``forward``
    # with one label, at a few elementwise passes over (Q, M) and no (Q, nq) scatter.

    def bin_position(self, sim: Tensor) -> Tensor:
        """Position of ``sim`` on the descending bin axis, in [0, nq - 1] (bin k sits at k)."""
        return ((self.max_sim - sim) / self.delta).clamp(0.0, self.nq - 1)

    def positive_bins(self, pos_sim: Tensor) -> tuple[Tensor, Tensor]:
        """Lower bin ``l`` (long, no gradient) and share ``f`` in bin ``l + 1`` of each positive ``(Q,)``."""
        t = self.bin_position(pos_sim)
        lower = t.detach().floor().clamp(max=self.nq - 2)
        return lower.long(), t - lower

    def ramp_offset(self, lower: Tensor, dtype: torch.dtype) -> Tensor:
        """``(Q,)`` offset ``o`` such that ``u = sim / delta + o`` (see above)."""
        return lower.to(dtype) + 1.0 - self.max_sim / self.delta

    def counts_from_sums(self, sums: Tensor, n: Tensor, lower: Tensor) -> Tensor:
        """``(Q, 2)`` counts ``C_l, C_{l+1}`` from ramp sums ``(Σ clamp(u, 0, 1), Σ clamp(u, -1, 0))`` of ``n`` entries."""
        c_l1 = torch.where(lower == self.nq - 2, n, sums[:, 1] + n)
        return torch.stack((sums[:, 0], c_l1), dim=1)

    def counts_from_ramp(self, u: Tensor, lower: Tensor, valid: Tensor | None = None) -> Tensor:
        """``(Q, 2)``: ``C_l`` and ``C_{l+1}`` of entries with ramp argument ``u (Q, M)``."""
        c_l = u.clamp(0.0, 1.0)
        c_l1 = u.clamp(-1.0, 0.0)
        if valid is None:
            n = u.new_full((u.shape[0],), float(u.shape[1]))
        else:
            c_l, c_l1 = c_l * valid, c_l1 * valid
            n = valid.sum(1).to(u.dtype)
        return self.counts_from_sums(torch.stack((c_l.sum(1), c_l1.sum(1)), dim=1), n, lower)

    def counts_from_product(self, queries: Tensor, database: Tensor, lower: Tensor, chunk_elements: int = 524_288
                            ) -> Tensor:
        """``(Q, 2)`` counts of similarities ``queries @ database.T`` without storing that matrix.

        Args:
            queries: ``(Q, D)``; database: ``(N, D)`` (unit vectors, so the product is cosine similarity).
            lower: ``(Q,)`` lower bin of each query's positive, from :meth:`positive_bins`.
            chunk_elements: similarities per chunk, forward and backward (cache-sized by default).
        """
        offset = self.ramp_offset(lower, queries.dtype)
        chunk = max(1, chunk_elements // max(1, database.shape[0]))
        sums = _RampSums.apply(queries, database, offset, 1.0 / self.delta, chunk)
        return self.counts_from_sums(sums, queries.new_full((queries.shape[0],), float(database.shape[0])), lower)

    def cumulative_counts(self, sim: Tensor, lower: Tensor, valid: Tensor | None = None) -> Tensor:
        """``(Q, 2)``: ``C_l`` and ``C_{l+1}`` of entries ``sim (Q, M)`` (optionally only where ``valid``)."""
        u = sim / self.delta + self.ramp_offset(lower, sim.dtype)[:, None]
        return self.counts_from_ramp(u, lower, valid)

    @staticmethod
    def ap_from_counts(share: Tensor, neg_counts: Tensor) -> Tensor:
        """AP ``(Q,)`` of one positive with bin share ``share (Q,)`` given its negatives' ``(Q, 2)`` counts."""
        c_l = (1.0 - share) + neg_counts[:, 0]
        c_l1 = 1.0 + neg_counts[:, 1]
        return (1.0 - share) ** 2 / c_l.clamp_min(1e-12) + share / c_l1

    def single_positive(self, pos_sim: Tensor, neg_sim: Tensor, neg_valid: Tensor | None = None) -> Tensor:
        """AP of queries with exactly one positive: ``pos_sim (Q,)``, ``neg_sim (Q, M)`` -> ``(Q,)``.

        Equal to ``forward(cat(pos_sim, neg_sim), labels=[1, 0, ...])``; cheaper for large ``M``.
        """
        lower, share = self.positive_bins(pos_sim)
        return self.ap_from_counts(share, self.cumulative_counts(neg_sim, lower, neg_valid))


def exact_average_precision(sim: Tensor, labels: Tensor) -> Tensor:
    """Exact (non-differentiable) AP of each row, for checks: ``(Q, M)`` -> ``(Q,)``.

    Ties are broken by column order (stable descending sort).
    """
    order = torch.sort(sim, dim=1, descending=True, stable=True).indices
    y = torch.gather(labels.to(sim.dtype), 1, order)
    hits = y.cumsum(1)
    ranks = torch.arange(1, sim.shape[1] + 1, dtype=sim.dtype, device=sim.device)
    return (y * hits / ranks).sum(1) / y.sum(1).clamp_min(1e-12)


class _RampSums(torch.autograd.Function):
    """``(Q, 2)``: ``Σ_j clamp(u, 0, 1)`` and ``Σ_j clamp(u, -1, 0)`` with ``u = scale q @ d.T + offset``.

    Chunked over queries; only the inputs are saved, and the backward pass recomputes ``u`` chunk by
    chunk, so the (Q, N) similarity matrix never exists as a whole (N = all distractors of a batch).
    """

    @staticmethod
    def forward(ctx, q: Tensor, d: Tensor, offset: Tensor, scale: float, chunk: int) -> Tensor:  # type: ignore[override]
        out = q.new_empty(q.shape[0], 2)
        for i in range(0, q.shape[0], chunk):
            u = torch.addmm(offset[i:i + chunk, None], q[i:i + chunk], d.T, alpha=scale)
            out[i:i + chunk, 0] = u.clamp(0.0, 1.0).sum(1)
            out[i:i + chunk, 1] = u.clamp(-1.0, 0.0).sum(1)
        ctx.save_for_backward(q, d, offset)
        ctx.scale, ctx.chunk = scale, chunk
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        q, d, offset = ctx.saved_tensors
        need_q, need_d = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_q = torch.zeros_like(q) if need_q else None
        grad_d = torch.zeros_like(d) if need_d else None
        zero = q.new_zeros(())
        for i in range(0, q.shape[0], ctx.chunk):
            sl = slice(i, i + ctx.chunk)
            u = torch.addmm(offset[sl, None], q[sl], d.T, alpha=ctx.scale)
            g0, g1 = grad[sl, 0:1], grad[sl, 1:2]
            # slope 1 of the first ramp on (0, 1), of the second on (-1, 0)
            gu = torch.where(u > 0, torch.where(u < 1, g0, zero), torch.where(u > -1, g1, zero)) * ctx.scale
            if need_q:
                grad_q[sl] = gu @ d
            if need_d:
                grad_d.addmm_(gu.T, q[sl])
        return grad_q, grad_d, None, None, None
