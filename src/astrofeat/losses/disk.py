"""DISK loss for HAFE-DISK (sec. III-A-2, eq. 7-12): REINFORCE over sampled features and matches.

    L_DISK = L_RE + λ_kp L_KP                                                            (10)

Feature sampling (eq. 8), per image: the detection map ``K (B, 1, H, W)`` (already in [0, 1]
through eq. 1) is cut into ``h x h`` cells (a remainder at the right/bottom edge is not sampled);
in each cell one pixel is proposed with probability ``softmax(K^u)_i``, the softmax taken over the
cell's detection values ``K_i`` themselves, exactly as eq. 8 writes it, and the proposal is
accepted with probability ``K_i``. So ``P(i|K) = softmax(K^u)_i K_i`` and
``log P(i|K) = log_softmax(K^u)_i + log K_i``. Because K lies in [0, 1], proposals within a cell
differ in probability by at most a factor e; the acceptance ``K_i`` does most of the selecting.

Matching (eq. 9), per pair, between the accepted features of image 1 (``A``) and image 2 (``B``):
``P(i<->j | δ) = softmax_j(-θ_M D_ij) · softmax_i(-θ_M D_ij)`` with ``D`` the L2 distances of the
(unit) descriptors sampled at the features.

Rewards: ``R_ij = rho_tp`` when feature ``j`` lies within ``epsilon`` px of feature ``i``'s true
location in image 2 (the flow at ``i``), ``R_ij = -rho_fp`` otherwise, and ``R_ij = 0`` for all
``j`` when ``i`` has no correspondence. ``rho_fp`` is the false-match *penalty* as Table 4 gives
it (range 0-0.5, optimised 0.0154); the original DISK's reward of -0.25 is ``rho_fp = 0.25``.

    L_RE = -Σ_ij P(i<->j | δ*) R_ij Γ_ij,
    Γ_ij = log P(i<->j | δ) + log P(i|K_A) + log P(j|K_B)                               (12), (7)
    L_KP = Σ_{i in F_A} log P(i|K_A) + Σ_{j in F_B} log P(j|K_B)                         (11)

``δ*`` are detached descriptors: ``P(·|δ*)`` only weighs the terms, so the descriptor gradient of
``L_RE`` equals that of the expected matching reward ``-Σ_ij P(i<->j|δ) R_ij`` (REINFORCE with the
matching distribution summed in closed form), and the detection maps get the score-function
gradient ``-Σ_j P_ij R_ij ∇ log P(i|K_A)``. Sums run over a pair's features; the loss is the mean
over the pairs of the batch (Adam is insensitive to the overall scale; λ_kp keeps its DISK meaning
per feature).

Descriptor term (``nce_weight > 0``; not part of the paper's loss): the REINFORCE reward reaches a
descriptor only through matches among the sampled features, a weak signal where the light changes and
few of them match. The term adds ``nce_weight * L_NCE`` with, per pair, up to ``nce_points`` accepted
image-1 features ``i`` whose true location ``x_i`` (the flow) lies in image 2,

    L_NCE = mean_i -log softmax_k(<d1_i, d2(x_k)> / T)[i],

``d2(x)`` image 2's unit descriptor map sampled bilinearly at ``x`` (the symmetric cross-entropy of
the ``n x n`` logits, image 2 to 1 as well): each descriptor must be nearer its own correspondence than
any other feature's. It trains the descriptors only (the sampled positions carry no gradient).

Descriptor-only fine-tuning (``reinforce_weight = 0``, ``anchor_weight > 0``): eq. 10 is weighed by
``reinforce_weight`` and the detection map is held near ``K_0``, that of the network the run started
from (the trainer passes it as ``reference``), by ``anchor_weight * mean_px (K - K_0)^2`` over both
images, so that a descriptor term can adapt the shared U-Net without moving the keypoints.

Penalty ramp: with ``penalty_ramp_steps > 0`` both penalties (``rho_fp`` and ``lambda_kp``) grow
linearly from 0 to their values over that many steps, as the original DISK eases them in so that
the network first learns to match before it is taught to be selective.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from astrofeat.losses.common import check_flow, check_stride1, loss_dtype, unpack_output


@dataclass
class DISKLossConfig:
    """Rewards, sampling and matching of the DISK loss; defaults are Table 4's optimised values."""

    rho_tp: float = 1.0  # reward of a correct match
    rho_fp: float = 0.0154  # penalty (>= 0) of a false match: R_ij = -rho_fp
    h: int = 8  # sampling cell size, px
    theta_M: float = 20.0  # inverse softmax temperature on descriptor L2 distances (eq. 9)
    epsilon: float = 3.82  # a match is correct within this many px of the true location
    lambda_kp: float = 0.001  # weight of the keypoint regulariser L_KP (eq. 10)
    penalty_ramp_steps: int = 0  # rho_fp and lambda_kp ramp linearly from 0 over this many steps (0: none)
    # Optional descriptor term (not in the paper; 0 = eq. 10 exactly): InfoNCE at the true locations, below
    nce_weight: float = 0.0
    nce_temperature: float = 0.05
    nce_points: int = 256  # most accepted image-1 features per pair that the term uses
    # Fine-tuning for the descriptors alone (not in the paper): L_RE + λ_kp L_KP weighed by reinforce_weight, and
    # the detection map held near that of the run's start (train.init) with weight anchor_weight, below
    reinforce_weight: float = 1.0
    anchor_weight: float = 0.0

    def __post_init__(self) -> None:
        checks = [
            (self.rho_tp > 0, "rho_tp must be > 0"),
            (self.rho_fp >= 0, "rho_fp is a penalty magnitude and must be >= 0 (Table 4 range 0-0.5; "
                               "the original DISK's reward -0.25 is rho_fp=0.25)"),
            (self.h >= 1, "h must be >= 1"),
            (self.theta_M > 0, "theta_M must be > 0"),
            (self.epsilon > 0, "epsilon must be > 0"),
            (self.lambda_kp >= 0, "lambda_kp must be >= 0"),
            (self.penalty_ramp_steps >= 0, "penalty_ramp_steps must be >= 0"),
            (self.nce_weight >= 0, "nce_weight must be >= 0"),
            (self.nce_temperature > 0, "nce_temperature must be > 0"),
            (self.nce_points >= 2, "nce_points must be >= 2"),
            (self.reinforce_weight >= 0, "reinforce_weight must be >= 0"),
            (self.anchor_weight >= 0, "anchor_weight must be >= 0"),
            (self.reinforce_weight > 0 or self.nce_weight > 0, "reinforce_weight and nce_weight are both 0: "
                                                               "nothing trains the descriptors"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"DISKLossConfig: {msg} (got {self})")

    def ramp_at(self, step: int) -> float:
        """Share of the penalties in force at ``step``."""
        if self.penalty_ramp_steps == 0:
            return 1.0
        return min(1.0, max(0, step) / self.penalty_ramp_steps)


def detection_log_probability(det: Tensor, h: int) -> Tensor:
    """Eq. 8 for every pixel of every cell: ``log P(i|K) = log_softmax(K^u)_i + log K_i``.

    Args:
        det: ``(B, 1, H, W)`` detection map ``K`` in [0, 1].
        h: cell size; the map is cut into ``(H // h) x (W // h)`` cells.

    Returns:
        ``(B, C, h*h)`` with ``C = (H // h) (W // h)`` cells in row-major order and pixels within a
        cell in row-major order.
    """
    cells = det_cells(det, h)
    return F.log_softmax(cells, dim=-1) + torch.log(cells.clamp_min(1e-12))


def det_cells(det: Tensor, h: int) -> Tensor:
    """``(B, 1, H, W)`` -> ``(B, C, h*h)`` cells (see :func:`detection_log_probability`)."""
    b, _, height, width = det.shape
    ch, cw = height // h, width // h
    if ch == 0 or cw == 0:
        raise ValueError(f"det: a {height}x{width} map holds no {h}x{h} cell")
    x = det[:, 0, :ch * h, :cw * h].reshape(b, ch, h, cw, h).permute(0, 1, 3, 2, 4)
    return x.reshape(b, ch * cw, h * h)


@dataclass
class Proposals:
    """One proposal per cell of each image (eq. 8)."""

    xy: Tensor  # (B, C, 2) long, pixel position (x, y)
    log_prob: Tensor  # (B, C) log P(i|K) of the proposal, with gradient
    accepted: Tensor  # (B, C) bool


def sample_proposals(det: Tensor, h: int, generator: torch.Generator | None = None) -> Proposals:
    """Propose one pixel per ``h x h`` cell by ``softmax(K^u)`` and accept it with probability ``K_i``.

    Args:
        det: ``(B, 1, H, W)`` detection map in [0, 1].
        h: cell size.
        generator: random source; draws are made on its device and moved to ``det``'s.
    """
    b, _, height, width = det.shape
    cw = width // h
    logp_all = detection_log_probability(det, h)  # (B, C, h*h)
    cells = det_cells(det, h).detach()
    n_cells = cells.shape[1]
    gdev = generator.device if generator is not None else det.device
    probs = torch.softmax(cells, dim=-1).reshape(-1, h * h)
    choice = torch.multinomial(probs.to(gdev), 1, generator=generator).to(det.device).view(b, n_cells)
    k = torch.gather(cells, 2, choice[..., None])[..., 0]
    accepted = torch.rand(b, n_cells, generator=generator, device=gdev).to(det.device) < k
    cell = torch.arange(n_cells, device=det.device)
    x = (cell % cw) * h + choice % h
    y = (cell // cw) * h + choice // h
    log_prob = torch.gather(logp_all, 2, choice[..., None])[..., 0]
    return Proposals(xy=torch.stack((x, y), dim=-1), log_prob=log_prob, accepted=accepted)


def match_log_probability(des_a: Tensor, des_b: Tensor, theta_M: float) -> Tensor:
    """Eq. 9 in log space: ``log softmax_j(-θ_M D)_ij + log softmax_i(-θ_M D)_ij``.

    Args:
        des_a: ``(N, D)`` descriptors of image 1's features; des_b: ``(M, D)`` of image 2's.
        theta_M: inverse temperature.

    Returns:
        ``(N, M)``.
    """
    d2 = (des_a.pow(2).sum(1)[:, None] + des_b.pow(2).sum(1)[None, :] - 2.0 * des_a @ des_b.T).clamp_min(0.0)
    logits = -theta_M * torch.sqrt(d2 + 1e-12)  # the tiny offset keeps the gradient finite at D = 0
    return F.log_softmax(logits, dim=1) + F.log_softmax(logits, dim=0)


def match_rewards(flow_a: Tensor, xy_b: Tensor, rho_tp: float, rho_fp: float, epsilon: float) -> Tensor:
    """Rewards ``R (N, M)`` of eq. 12.

    Args:
        flow_a: ``(N, 2)`` true position in image 2 of each image-1 feature, NaN where none.
        xy_b: ``(M, 2)`` image-2 feature positions.
        rho_tp: reward of a correct match; rho_fp: penalty (>= 0) of a false one.
        epsilon: correctness radius, px.
    """
    has = torch.isfinite(flow_a).all(-1)  # (N,)
    dist = torch.linalg.norm(torch.nan_to_num(flow_a)[:, None, :] - xy_b[None, :, :].to(flow_a.dtype), dim=-1)
    r = torch.where(dist <= epsilon, flow_a.new_tensor(rho_tp), flow_a.new_tensor(-rho_fp))
    return torch.where(has[:, None], r, torch.zeros_like(r))


def reinforce_loss(des_a: Tensor, des_b: Tensor, log_p_a: Tensor, log_p_b: Tensor, rewards: Tensor,
                   theta_M: float) -> tuple[Tensor, Tensor]:
    """Eq. 12 for one pair: ``L_RE = -Σ_ij P(i<->j | δ*) R_ij Γ_ij``.

    Args:
        des_a, des_b: ``(N, D)``, ``(M, D)`` unit descriptors (with gradient).
        log_p_a, log_p_b: ``(N,)``, ``(M,)`` ``log P(i|K)`` of the features (eq. 8).
        rewards: ``(N, M)``.
        theta_M: inverse temperature of eq. 9.

    Returns:
        ``L_RE`` (scalar) and the detached match probabilities ``P(i<->j | δ*) (N, M)``.
    """
    log_match = match_log_probability(des_a, des_b, theta_M)
    weight = log_match.detach().exp()  # P(i<->j | δ*): the detached copy weighs, Γ carries the gradient
    gamma = log_match + log_p_a[:, None] + log_p_b[None, :]
    return -(weight * rewards * gamma).sum(), weight


class DISKLoss(nn.Module):
    """Eq. 7-12: ``loss(out1, out2, aflow, step, generator) -> (total, terms)``.

    Args:
        config: :class:`DISKLossConfig` (default: Table 4).
    """

    def __init__(self, config: DISKLossConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else DISKLossConfig()

    def forward(self, out1: Mapping[str, Tensor], out2: Mapping[str, Tensor], aflow: Tensor, step: int,
                generator: torch.Generator | None = None, reference: Tensor | None = None
                ) -> tuple[Tensor, dict[str, float]]:
        """Total loss (scalar tensor) and its terms (floats, for logging).

        Args:
            out1, out2: network outputs for images 1 and 2: ``des (B, D, H, W)`` (stride 1) and
                ``det (B, 1, H, W)`` in [0, 1].
            aflow: ``(B, H, W, 2)`` float, position in image 2 of each image-1 pixel, NaN where none.
            step: training step, for the penalty ramp.
            generator: random source of the feature sampling.
            reference: ``(2B, 1, H, W)`` detection maps of the start network on images 1 then 2 (needed
                when ``anchor_weight > 0``, ignored otherwise).

        Terms: ``total``, ``reinforce`` and ``keypoint`` (mean per pair, ``keypoint`` unweighted),
        ``n_proposals`` and ``n_accepted`` (mean per image), ``expected_reward`` (``Σ P R`` per pair),
        ``precision`` (share of correct mutual-nearest-neighbour matches among those whose image-1
        feature has a correspondence; 0 when there are none) and ``n_matches``, ``rho_fp`` and
        ``lambda_kp`` in force.
        """
        c = self.config
        des1, det1 = unpack_output(out1, "out1", ("des", "det"))
        des2, det2 = unpack_output(out2, "out2", ("des", "det"))
        check_stride1(des1, det1, "out1", "DISKLoss")
        check_stride1(des2, det2, "out2", "DISKLoss")
        aflow = check_flow(aflow, det1)
        if det2.shape[0] != det1.shape[0]:
            raise ValueError(f"out2: batch size {det2.shape[0]} does not match out1's {det1.shape[0]}")
        ramp = c.ramp_at(step)
        rho_fp, lambda_kp = c.rho_fp * ramp, c.lambda_kp * ramp

        with torch.autocast(device_type=det1.device.type, enabled=False):
            prop1 = sample_proposals(det1, c.h, generator)
            prop2 = sample_proposals(det2, c.h, generator)
            # gather every accepted feature's descriptor at once (one backward scatter per map), then split by pair
            feats1, feats2 = _accepted(prop1, des1), _accepted(prop2, des2)
            l_re, l_kp, l_nce, reward, n_correct, n_matches = [], [], [], 0.0, 0, 0
            for b in range(det1.shape[0]):
                (xy_a, logp_a, d_a), (xy_b, logp_b, d_b) = feats1[b], feats2[b]
                l_kp.append(logp_a.sum() + logp_b.sum())
                if xy_a.shape[0] == 0 or xy_b.shape[0] == 0:
                    l_re.append(logp_a.sum() * 0.0)
                    continue
                flow_a = aflow[b, xy_a[:, 1], xy_a[:, 0]]
                rewards = match_rewards(flow_a, xy_b, c.rho_tp, rho_fp, c.epsilon)
                loss_b, weight = reinforce_loss(d_a, d_b, logp_a, logp_b, rewards, c.theta_M)
                l_re.append(loss_b)
                if c.nce_weight > 0:
                    l_nce.append(correspondence_infonce(d_a, flow_a, des2[b], c.nce_points, c.nce_temperature,
                                                        generator))
                reward += float((weight * rewards).sum())
                correct, matched = _mutual_nn_precision(d_a.detach(), d_b.detach(), flow_a, xy_b, c.epsilon)
                n_correct, n_matches = n_correct + correct, n_matches + matched
            l_re_t = torch.stack(l_re).mean()
            l_kp_t = torch.stack(l_kp).mean()
            total = c.reinforce_weight * (l_re_t + lambda_kp * l_kp_t)
            l_nce_t = torch.stack(l_nce).mean() if l_nce else total.new_zeros(())
            if c.nce_weight > 0:
                total = total + c.nce_weight * l_nce_t
            if c.anchor_weight > 0:
                if reference is None or reference.shape != (2 * det1.shape[0], *det1.shape[1:]):
                    raise ValueError("DISKLoss: anchor_weight > 0 needs reference, the start network's detection "
                                     f"maps of shape {(2 * det1.shape[0], *det1.shape[1:])} (got "
                                     f"{None if reference is None else tuple(reference.shape)})")
                det = loss_dtype(torch.cat([det1, det2]))
                l_anchor_t = (det - loss_dtype(reference).detach()).pow(2).mean()
                total = total + c.anchor_weight * l_anchor_t

        n_img = det1.shape[0]
        terms = {
            "total": float(total.detach()),
            "reinforce": float(l_re_t.detach()),
            "keypoint": float(l_kp_t.detach()),
            "n_proposals": float(prop1.accepted.shape[1]),
            "n_accepted": float(prop1.accepted.sum() + prop2.accepted.sum()) / (2 * n_img),
            "expected_reward": reward / n_img,
            "precision": n_correct / n_matches if n_matches else 0.0,
            "n_matches": float(n_matches),
            "rho_fp": rho_fp,
            "lambda_kp": lambda_kp,
        }
        if c.nce_weight > 0:
            terms["nce"] = float(l_nce_t.detach())
        if c.anchor_weight > 0:
            terms["anchor"] = float(l_anchor_t.detach())
        return total, terms


def correspondence_infonce(d_a: Tensor, flow_a: Tensor, des_b: Tensor, n_max: int, temperature: float,
                           generator: torch.Generator | None = None) -> Tensor:
    """The descriptor term ``L_NCE`` of one pair (module docstring).

    Args:
        d_a: ``(n, D)`` unit descriptors of image 1's accepted features.
        flow_a: ``(n, 2)`` their true ``(x, y)`` in image 2, NaN where none.
        des_b: ``(D, H, W)`` image 2's descriptor map (any norm; sampled, then normalised).
        n_max: most features used (a random subset beyond it).
        temperature: ``T``.

    Returns a scalar: 0 (with a graph) when fewer than 2 features have a location inside image 2.
    """
    _, height, width = des_b.shape
    ok = torch.isfinite(flow_a).all(-1)
    ok &= (flow_a[:, 0] >= 0) & (flow_a[:, 0] <= width - 1) & (flow_a[:, 1] >= 0) & (flow_a[:, 1] <= height - 1)
    idx = ok.nonzero(as_tuple=True)[0]
    if idx.numel() < 2:
        return d_a.sum() * 0.0 + des_b.sum() * 0.0
    if idx.numel() > n_max:
        gdev = generator.device if generator is not None else idx.device
        idx = idx[torch.randperm(idx.numel(), generator=generator, device=gdev)[:n_max].to(idx.device)]
    xy = flow_a[idx].to(torch.float32)
    grid = torch.stack([2 * xy[:, 0] / max(width - 1, 1) - 1, 2 * xy[:, 1] / max(height - 1, 1) - 1], -1)
    t = F.grid_sample(loss_dtype(des_b)[None], grid[None, None], mode="bilinear", align_corners=True)[0, :, 0]
    t = F.normalize(t.t(), dim=-1)  # (n, D)
    logits = d_a[idx] @ t.t() / temperature
    target = torch.arange(idx.numel(), device=logits.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target))


def _accepted(prop: Proposals, des: Tensor) -> list[tuple[Tensor, Tensor, Tensor]]:
    """Per image: accepted positions ``(n, 2)``, their ``log P(i|K)`` ``(n,)`` and unit descriptors ``(n, D)``."""
    b_idx, c_idx = prop.accepted.nonzero(as_tuple=True)  # sorted by image
    xy = prop.xy[b_idx, c_idx]
    desc = F.normalize(loss_dtype(des[b_idx, :, xy[:, 1], xy[:, 0]]), dim=-1)
    logp = prop.log_prob[b_idx, c_idx]
    counts = prop.accepted.sum(1).tolist()
    return list(zip(xy.split(counts), logp.split(counts), desc.split(counts)))


def _mutual_nn_precision(des_a: Tensor, des_b: Tensor, flow_a: Tensor, xy_b: Tensor, epsilon: float
                         ) -> tuple[int, int]:
    """Correct and total mutual-nearest-neighbour descriptor matches whose image-1 feature has a correspondence."""
    sim = des_a @ des_b.T  # unit vectors: most similar = nearest in L2
    fwd = sim.argmax(1)
    bwd = sim.argmax(0)
    i = torch.arange(sim.shape[0], device=sim.device)
    mutual = (bwd[fwd] == i) & torch.isfinite(flow_a).all(-1)
    if not bool(mutual.any()):
        return 0, 0
    err = torch.linalg.norm(flow_a[mutual] - xy_b[fwd[mutual]].to(flow_a.dtype), dim=-1)
    return int((err <= epsilon).sum()), int(mutual.sum())
