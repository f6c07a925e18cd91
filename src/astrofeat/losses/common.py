"""Input checks and small helpers shared by the training losses.

Every network returns ``dict(des=(B, D, H/s, W/s) L2-normalised, det=(B, 1, H, W), qlt=(B, 1, H, W))``
(DESIGN.md, "Dense network output"). The losses compute in float32 even inside a bf16 autocast
region (AP bin counts and log-probabilities lose too much in bf16): detection maps are cast on
entry, descriptor maps only where they are sampled. Float64 inputs stay float64 so that
``torch.autograd.gradcheck`` can be run on them.
"""
from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor


def loss_dtype(t: Tensor) -> Tensor:
    """``t`` as float64 if it is float64, else as float32."""
    return t if t.dtype == torch.float64 else t.float()


def unpack_output(out: Mapping[str, Tensor], name: str, keys: tuple[str, ...] = ("des", "det", "qlt")
                  ) -> tuple[Tensor, ...]:
    """The tensors ``keys`` of one network output, checked against the dense-output contract.

    Raises ``ValueError`` naming ``name`` (e.g. ``"out1"``) and the offending key.
    """
    if not isinstance(out, Mapping):
        raise ValueError(f"{name}: expected a dict with keys {keys}, got {type(out).__name__}")
    missing = [k for k in keys if k not in out]
    if missing:
        raise ValueError(f"{name}: missing key(s) {missing}; network outputs are dict(des, det, qlt)")
    result = []
    for k in keys:
        t = out[k]
        if not isinstance(t, Tensor) or t.ndim != 4:
            shape = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"{name}[{k!r}]: expected a (B, C, H, W) tensor, got {shape}")
        if k in ("det", "qlt") and t.shape[1] != 1:
            raise ValueError(f"{name}[{k!r}]: expected one channel (B, 1, H, W), got {tuple(t.shape)}")
        # dense descriptor maps stay in their dtype (bf16 under autocast): the losses cast only what
        # they sample, instead of copying the whole (B, D, H, W) map to float32
        result.append(t if k == "des" else loss_dtype(t))
    return tuple(result)


def check_flow(aflow: Tensor, det1: Tensor) -> Tensor:
    """``aflow (B, H, W, 2)`` checked against image 1's ``det1 (B, 1, H, W)``; returned in the loss dtype."""
    if not isinstance(aflow, Tensor) or aflow.ndim != 4 or aflow.shape[-1] != 2:
        shape = tuple(aflow.shape) if isinstance(aflow, Tensor) else type(aflow).__name__
        raise ValueError(f"aflow: expected (B, H, W, 2) positions in image 2, got {shape}")
    b, _, h, w = det1.shape
    if tuple(aflow.shape[:3]) != (b, h, w):
        raise ValueError(f"aflow: shape {tuple(aflow.shape)} does not fit image 1's maps {tuple(det1.shape)}; "
                         f"expected ({b}, {h}, {w}, 2)")
    return loss_dtype(aflow)


def check_stride1(des: Tensor, det: Tensor, name: str, loss: str) -> None:
    """Raise unless ``des`` is at full resolution (stride 1) like ``det``."""
    if des.shape[0] != det.shape[0] or des.shape[2:] != det.shape[2:]:
        raise ValueError(f"{name}['des']: {loss} needs stride-1 descriptors at the detection map's resolution "
                         f"{tuple(det.shape[2:])}, got {tuple(des.shape)}")


def flow_targets(aflow: Tensor, height2: int, width2: int) -> tuple[Tensor, Tensor]:
    """Nearest image-2 pixel of each image-1 pixel and whether it has one.

    Args:
        aflow: ``(B, H, W, 2)`` positions ``(x, y)`` in image 2, NaN where none.
        height2, width2: image 2's size.

    Returns:
        ``xy2 (B, H, W, 2)`` long, the rounded position (0 where invalid), and ``valid (B, H, W)`` bool:
        finite and inside image 2 (pixel centres at integers, so inside means within [-0.5, W2 - 0.5)).
    """
    finite = torch.isfinite(aflow).all(-1)
    rounded = torch.floor(torch.where(finite[..., None], aflow, torch.zeros_like(aflow)) + 0.5)
    inside = (rounded[..., 0] >= 0) & (rounded[..., 0] < width2) & (rounded[..., 1] >= 0) & (rounded[..., 1] < height2)
    valid = finite & inside
    xy2 = torch.where(valid[..., None], rounded, torch.zeros_like(rounded)).long()
    return xy2, valid


def ring_offsets(r_inner: float, r_outer: float, outer_inclusive: bool, device: torch.device | None = None
                 ) -> Tensor:
    """Integer pixel offsets ``(K, 2)`` (dx, dy) with ``r_inner <= |d| <= r_outer`` (``< r_outer`` if not inclusive)."""
    r = int(r_outer)
    d = torch.arange(-r, r + 1, device=device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    d2 = dx * dx + dy * dy
    outer = (d2 <= r_outer * r_outer) if outer_inclusive else (d2 < r_outer * r_outer)
    keep = (d2 >= r_inner * r_inner) & outer
    return torch.stack((dx[keep], dy[keep]), dim=1)


class _GatheredCosine(torch.autograd.Function):
    """Forward and backward of :func:`gathered_cosine`, chunked so nothing of size (Q, K, D) is kept."""

    @staticmethod
    def forward(ctx, queries: Tensor, table: Tensor, index: Tensor, chunk: int) -> Tensor:  # type: ignore[override]
        q_n, k_n = index.shape
        out = queries.new_empty(index.shape)
        for i in range(0, q_n, chunk):
            idx = index[i:i + chunk]
            g = table.index_select(0, idx.reshape(-1)).view(idx.shape[0], k_n, -1).to(queries.dtype)  # (Qc, K, D)
            dots = torch.bmm(g, queries[i:i + chunk, :, None])[..., 0]
            out[i:i + chunk] = dots / g.norm(dim=-1).clamp_min(1e-12)
        ctx.save_for_backward(queries, table, index)
        ctx.chunk = chunk
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        queries, table, index = ctx.saved_tensors
        need_q, need_t = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_q = torch.zeros_like(queries) if need_q else None
        grad_t = torch.zeros_like(table) if need_t else None
        q_n, k_n = index.shape
        for i in range(0, q_n, ctx.chunk):
            idx = index[i:i + ctx.chunk]
            q = queries[i:i + ctx.chunk]
            g = table.index_select(0, idx.reshape(-1)).view(idx.shape[0], k_n, -1).to(queries.dtype)
            norm = g.norm(dim=-1).clamp_min(1e-12)
            a = grad_out[i:i + ctx.chunk] / norm  # (Qc, K)
            if need_q:
                grad_q[i:i + ctx.chunk] = torch.bmm(a[:, None, :], g)[:, 0]
            if need_t:
                cos = torch.bmm(g, q[:, :, None])[..., 0] / norm
                # d cos(q, t) / dt = (q - cos t / |t|) / |t|
                contrib = torch.addcmul(a[..., None] * q[:, None, :], (a * cos / norm)[..., None], g, value=-1.0)
                grad_t.index_add_(0, idx.reshape(-1), contrib.view(-1, table.shape[1]).to(table.dtype))
        return grad_q, grad_t, None, None


def gathered_cosine(queries: Tensor, table: Tensor, index: Tensor, chunk: int = 256) -> Tensor:
    """``out[q, k] = <queries[q], table[index[q, k]]> / |table[index[q, k]]|``.

    The cosine similarity of each (unit) query to ``K`` rows of a large table (e.g. every pixel
    descriptor of a batch), without materialising the ``(Q, K, D)`` gathered tensor for autograd:
    forward and backward regather in chunks of ``chunk`` queries, and only the inputs are saved.

    Args:
        queries: ``(Q, D)``, expected L2-normalised (the table rows are normalised here).
        table: ``(N, D)``, any float dtype (e.g. bf16); gathered rows are computed in ``queries``' dtype.
        index: ``(Q, K)`` long row indices into ``table``.
        chunk: queries per chunk (memory ``chunk * K * D`` transiently).

    Returns:
        ``(Q, K)`` similarities.
    """
    if queries.ndim != 2 or table.ndim != 2 or queries.shape[1] != table.shape[1]:
        raise ValueError(f"gathered_cosine: need queries (Q, D) and table (N, D), got {tuple(queries.shape)}, "
                         f"{tuple(table.shape)}")
    if index.ndim != 2 or index.shape[0] != queries.shape[0]:
        raise ValueError(f"gathered_cosine: index must be (Q, K) with Q={queries.shape[0]}, got {tuple(index.shape)}")
    return _GatheredCosine.apply(queries, table, index, int(chunk))
