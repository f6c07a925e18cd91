"""Training losses on hand-made cases: AP, R2D2 (eq. 2-6), DISK (eq. 7-12), distillation (eq. 13)."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch.autograd import gradcheck

from astrofeat.config import load_config
from astrofeat.losses import APLoss, DISKLoss, DISKLossConfig, DistillLoss, R2D2Loss, R2D2LossConfig
from astrofeat.losses.ap import exact_average_precision
from astrofeat.losses.common import flow_targets, gathered_cosine, ring_offsets
from astrofeat.losses.disk import (det_cells, detection_log_probability, match_log_probability, match_rewards,
                                   correspondence_infonce, reinforce_loss, sample_proposals)
from astrofeat.losses.distill import pool_teacher_descriptors
from astrofeat.losses.r2d2 import cosim_loss, peaky_loss, sample_queries, warp_repeatability

torch.set_num_threads(min(2, torch.get_num_threads()))


def assert_close(actual: torch.Tensor, expected: torch.Tensor, atol: float = 1e-6) -> None:
    """Max-abs comparison (``torch.testing.assert_close`` costs seconds of imports on first use)."""
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    err = (actual.double() - expected.double()).abs().max().item()
    assert err <= atol, f"max abs difference {err} > {atol}"


def identity_flow(b: int, h: int, w: int, shift: tuple[float, float] = (0.0, 0.0),
                  dtype: torch.dtype = torch.float32) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    return torch.stack((xs + shift[0], ys + shift[1]), dim=-1)[None].repeat(b, 1, 1, 1)


def unit_map(b: int, d: int, h: int, w: int, seed: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(b, d, h, w, generator=g, dtype=dtype), dim=1)


# ---------------------------------------------------------------- AP ---------------------------------------------

def test_ap_is_one_for_a_perfect_ranking_and_drops_when_swapped():
    ap = APLoss(nq=20, min=0.0, max=1.0)
    sim = torch.tensor([[0.95, 0.90, 0.40, 0.30, 0.10]])
    perfect = torch.tensor([[1.0, 1.0, 0.0, 0.0, 0.0]])
    swapped = torch.tensor([[1.0, 0.0, 1.0, 0.0, 0.0]])  # second positive below a negative
    assert ap(sim, perfect).item() == pytest.approx(1.0, abs=1e-6)
    assert ap(sim, swapped).item() < 0.9
    # one positive per query through the closed form
    assert ap.single_positive(sim[:, 0], sim[:, 2:]).item() == pytest.approx(1.0, abs=1e-6)
    # on bin centres (nq = 11, Δ = 0.1) the rank-3 positive has AP exactly 1/3
    on_centres = torch.tensor([[0.4, 0.9, 0.8, 0.3, 0.1]])
    assert APLoss(nq=11).single_positive(on_centres[:, 0], on_centres[:, 1:]).item() == pytest.approx(1 / 3, abs=1e-6)


def test_ap_matches_hand_computed_value():
    sim = torch.tensor([[0.9, 0.8, 0.7, 0.6]])
    labels = torch.tensor([[1.0, 0.0, 1.0, 0.0]])
    hand = (1 / 1 + 2 / 3) / 2  # precision at the two positives' ranks
    assert exact_average_precision(sim, labels).item() == pytest.approx(hand)
    # similarities on bin centres (Δ = 0.1): quantisation is exact
    assert APLoss(nq=11)(sim, labels).item() == pytest.approx(hand, abs=1e-6)
    # default bins (Δ = 1/19): within the quantisation tolerance
    assert APLoss(nq=20)(sim, labels).item() == pytest.approx(hand, abs=0.03)


def test_ap_valid_mask_equals_dropping_the_entries_and_closed_form_equals_histogram():
    g = torch.Generator().manual_seed(0)
    ap = APLoss(nq=20)
    sim = torch.rand(64, 40, generator=g, dtype=torch.float64) * 1.4 - 0.3
    labels = torch.zeros_like(sim)
    labels[:, 0] = 1
    valid = torch.rand(64, 40, generator=g) > 0.3
    valid[:, 0] = True
    row = 5
    keep = valid[row]
    dropped = ap(sim[row:row + 1, keep], labels[row:row + 1, keep])
    assert ap(sim, labels, valid)[row].item() == pytest.approx(dropped.item(), abs=1e-12)
    closed = ap.single_positive(sim[:, 0], sim[:, 1:], valid[:, 1:])
    assert_close(closed, ap(sim, labels, valid), atol=1e-12)


def test_ap_counts_from_matrix_product_match_explicit_counts_with_gradients():
    g = torch.Generator().manual_seed(1)
    ap = APLoss(nq=20)
    q = F.normalize(torch.randn(9, 5, generator=g, dtype=torch.float64), dim=1).requires_grad_()
    d = F.normalize(torch.randn(13, 5, generator=g, dtype=torch.float64), dim=1).requires_grad_()
    pos = torch.rand(9, generator=g, dtype=torch.float64)
    pos[0] = -0.5  # a positive in the open lowest bin
    lower, _ = ap.positive_bins(pos)
    explicit = ap.cumulative_counts(q @ d.T, lower)
    fused = ap.counts_from_product(q, d, lower, chunk_elements=26)  # several chunks
    assert_close(fused, explicit, atol=1e-12)
    w = torch.randn(9, 2, generator=g, dtype=torch.float64)
    g_explicit = torch.autograd.grad((explicit * w).sum(), (q, d))
    g_fused = torch.autograd.grad((fused * w).sum(), (q, d))
    for a, b in zip(g_explicit, g_fused):
        assert_close(a, b, atol=1e-12)
    assert gradcheck(lambda q_, d_: ap.counts_from_product(q_, d_, lower, chunk_elements=26), (q, d))


def test_ap_gradcheck():
    g = torch.Generator().manual_seed(2)
    sim = (torch.rand(4, 7, generator=g, dtype=torch.float64) * 1.2 - 0.1).requires_grad_()
    labels = (torch.rand(4, 7, generator=g) > 0.6).double()
    labels[:, 0] = 1
    ap = APLoss(nq=10)
    assert gradcheck(lambda s: ap(s, labels), (sim,))
    assert gradcheck(lambda s: ap.single_positive(s[:, 0], s[:, 1:]), (sim,))


def test_ap_rejects_bad_arguments():
    with pytest.raises(ValueError, match="nq"):
        APLoss(nq=1)
    with pytest.raises(ValueError, match="max"):
        APLoss(min=1.0, max=0.0)
    with pytest.raises(ValueError, match="labels shape"):
        APLoss()(torch.zeros(2, 3), torch.zeros(2, 4))


# ---------------------------------------------------------------- R2D2 -------------------------------------------

def test_cosim_is_minus_one_for_identical_patches():
    rep = torch.rand(2, 1, 30, 30, generator=torch.Generator().manual_seed(3))
    flow = identity_flow(2, 30, 30)
    assert cosim_loss(rep, warp_repeatability(rep.clone(), flow), 21).item() == pytest.approx(-1.0, abs=1e-5)
    # a scaled copy has the same cosine similarity
    assert cosim_loss(rep, warp_repeatability(0.5 * rep, flow), 21).item() == pytest.approx(-1.0, abs=1e-5)
    # unrelated maps are less similar
    other = torch.rand(2, 1, 30, 30, generator=torch.Generator().manual_seed(4))
    assert cosim_loss(rep, warp_repeatability(other, flow), 21).item() > -0.9


def test_warp_takes_bottom_right_value_where_there_is_no_correspondence():
    rep2 = torch.arange(20.0).view(1, 1, 4, 5)
    flow = identity_flow(1, 4, 5)
    flow[0, 0, 0] = float("nan")  # no correspondence
    flow[0, 1, 1] = torch.tensor([7.0, 1.0])  # off image 2
    flow[0, 2, 2] = torch.tensor([1.5, 0.0])  # sub-pixel: bilinear
    warped = warp_repeatability(rep2, flow)[0, 0]
    assert warped[0, 0].item() == rep2[0, 0, -1, -1].item()
    assert warped[1, 1].item() == rep2[0, 0, -1, -1].item()
    assert warped[2, 2].item() == pytest.approx(1.5)
    assert warped[3, 4].item() == rep2[0, 0, 3, 4].item()


def test_peaky_is_zero_on_a_constant_map_and_near_minus_one_for_one_peak_per_window():
    n = 21
    assert peaky_loss(torch.full((2, 1, 50, 50), 0.3), n).item() == pytest.approx(0.0, abs=1e-7)
    lattice = torch.zeros(1, 1, 3 * n, 3 * n)
    lattice[..., ::n, ::n] = 1.0  # every n x n window holds exactly one peak
    assert peaky_loss(lattice, n).item() == pytest.approx(-(1 - 1 / n ** 2), abs=1e-6)


def test_kappa_warms_up_linearly_and_weights_follow_eq3():
    cfg = R2D2LossConfig()
    assert cfg.kappa_at(0) == 0.0
    assert cfg.kappa_at(750) == pytest.approx(cfg.kappa / 2)
    assert cfg.kappa_at(10_000) == cfg.kappa
    assert (cfg.a, cfg.b) == pytest.approx((2 * 0.5 * 0.1, 2 * 0.5 * 0.1))
    assert R2D2LossConfig(kappa_warmup_steps=0).kappa_at(0) == cfg.kappa
    with pytest.raises(ValueError, match="r_pos < r_neg"):
        R2D2LossConfig(r_pos=5, r_neg=5)
    cfg2 = load_config(R2D2LossConfig, overrides=["r_neg=14", "alpha=0.2"])
    assert (cfg2.r_neg, cfg2.alpha) == (14, 0.2)


def r2d2_outputs(b, d, h, w, seed, same_as=None, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    des = same_as["des"].detach().clone() if same_as is not None else unit_map(b, d, h, w, seed, dtype)
    return dict(des=des.requires_grad_(), det=torch.rand(b, 1, h, w, generator=g, dtype=dtype).requires_grad_(),
                qlt=torch.rand(b, 1, h, w, generator=g, dtype=dtype).requires_grad_())


def test_r2d2_ap_is_high_for_matching_descriptors_and_low_for_unrelated_ones():
    b, d, h, w = 2, 32, 48, 48
    loss = R2D2Loss(R2D2LossConfig(r_neg=6, n_rep=8))
    out1 = r2d2_outputs(b, d, h, w, 0)
    flow = identity_flow(b, h, w)
    same = r2d2_outputs(b, d, h, w, 1, same_as=out1)
    total, terms = loss(out1, same, flow, step=10_000, generator=torch.Generator().manual_seed(0))
    assert terms["n_queries"] == round(h * w / 64) * b
    assert terms["ap"] > 0.95
    other = r2d2_outputs(b, d, h, w, 2)
    _, terms_other = loss(out1, other, flow, step=10_000, generator=torch.Generator().manual_seed(0))
    assert terms_other["ap"] < 0.2
    # eq. 2 combines the terms with eq. 3's weights
    c = loss.config
    assert terms["total"] == pytest.approx(terms["ap_kappa"] + c.a * terms["cosim"] + c.b * terms["peaky"], abs=1e-5)
    total.backward()
    assert out1["des"].grad is not None and torch.isfinite(out1["des"].grad).all()
    assert out1["qlt"].grad.abs().sum() > 0 and same["det"].grad.abs().sum() > 0
    # descriptors are normalised where sampled, so unnormalised maps (a model's des_raw) give the same loss
    g = torch.Generator().manual_seed(3)
    raw1 = dict(out1, des=out1["des"].detach() * (0.5 + torch.rand(b, 1, h, w, generator=g)))
    raw2 = dict(other, des=other["des"].detach() * (0.5 + torch.rand(b, 1, h, w, generator=g)))
    _, terms_raw = loss(raw1, raw2, flow, step=10_000, generator=torch.Generator().manual_seed(0))
    assert terms_raw["ap"] == pytest.approx(terms_other["ap"], abs=1e-5)


def test_losses_run_on_bf16_maps_in_float32():
    b, d, h, w = 2, 32, 32, 32
    out1, out2 = r2d2_outputs(b, d, h, w, 30), r2d2_outputs(b, d, h, w, 31)
    out2["des"] = F.normalize(out1["des"].detach() + 0.3 * out2["des"].detach(), dim=1)
    half1 = {k: v.detach().bfloat16().requires_grad_() for k, v in out1.items()}
    half2 = {k: v.detach().bfloat16().requires_grad_() for k, v in out2.items()}
    flow = identity_flow(b, h, w)
    r2d2 = R2D2Loss(R2D2LossConfig(n_rep=8, r_neg=6))
    _, ref = r2d2(out1, out2, flow, 2000, torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, terms = r2d2(half1, half2, flow, 2000, torch.Generator().manual_seed(0))
    assert total.dtype == torch.float32
    assert terms["ap"] == pytest.approx(ref["ap"], abs=0.03)
    total.backward()
    assert half1["des"].grad.dtype == torch.bfloat16 and torch.isfinite(half2["des"].grad.float()).all()
    disk_total, _ = DISKLoss(DISKLossConfig(h=4))(half1, half2, flow, 0, torch.Generator().manual_seed(0))
    assert disk_total.dtype == torch.float32 and torch.isfinite(disk_total)


def test_r2d2_ap_equals_brute_force_lists():
    """Sampled queries, positives, ring negatives and distractor exclusion against explicit lists."""
    b, d, h, w = 2, 8, 24, 24
    cfg = R2D2LossConfig(r_pos=1, r_neg=4, n_rep=6, query_ratio=1 / 16, distractor_ratio=1 / 8)
    loss = R2D2Loss(cfg)
    des1, des2 = unit_map(b, d, h, w, 5, torch.float64), unit_map(b, d, h, w, 6, torch.float64)
    des2 = F.normalize(des2 + 1.5 * des1.roll(1, dims=3), dim=1)  # descriptors similar to a shifted copy
    flow = identity_flow(b, h, w, shift=(1.2, -0.4), dtype=torch.float64)
    flow[0, :5] = float("nan")
    qlt = torch.ones(b, 1, h, w, dtype=torch.float64)
    _, ap_mean, _, n_q, n_d = loss.ap_kappa_loss(des1, qlt, des2, flow, 0.5, torch.Generator().manual_seed(7))

    xy2, valid = flow_targets(flow, h, w)
    s = sample_queries(valid, xy2, h, w, cfg.query_ratio, cfg.distractor_ratio, torch.Generator().manual_seed(7))
    assert valid[s.q_b, s.q_yx1[:, 0], s.q_yx1[:, 1]].all()
    pos_off, neg_off = ring_offsets(0, 1, True), ring_offsets(4, 5, False)
    ap = APLoss(nq=cfg.nq)
    aps = []
    for qi in range(n_q):
        bq, (y1, x1), (x2, y2) = int(s.q_b[qi]), s.q_yx1[qi].tolist(), s.q_xy2[qi].tolist()
        q = des1[bq, :, y1, x1]

        def sims(offsets):
            out = []
            for dx, dy in offsets.tolist():
                if 0 <= x2 + dx < w and 0 <= y2 + dy < h:
                    out.append(float(q @ des2[bq, :, y2 + dy, x2 + dx]))
            return out

        pos = max(sims(pos_off))
        negs = sims(neg_off)
        for db, (dx, dy) in zip(s.d_b.tolist(), s.d_xy.tolist()):
            if db != bq or (dx - x2) ** 2 + (dy - y2) ** 2 >= 16:
                negs.append(float(q @ des2[db, :, dy, dx]))
        row = torch.tensor([[pos] + negs], dtype=torch.float64)
        labels = torch.zeros_like(row)
        labels[0, 0] = 1
        aps.append(ap(row, labels).item())
    assert n_d == round(b * h * w / 8)
    assert ap_mean == pytest.approx(sum(aps) / len(aps), abs=1e-9)


def test_gathered_cosine_gradcheck():
    g = torch.Generator().manual_seed(8)
    q = F.normalize(torch.randn(5, 4, generator=g, dtype=torch.float64), dim=1).requires_grad_()
    table = torch.randn(11, 4, generator=g, dtype=torch.float64).requires_grad_()
    index = torch.randint(0, 11, (5, 6), generator=g)
    ref = F.normalize(table[index], dim=-1) @ q[:, :, None]
    assert_close(gathered_cosine(q, table, index, chunk=2), ref[..., 0])
    assert gradcheck(lambda q_, t_: gathered_cosine(q_, t_, index, chunk=2), (q, table))


def test_r2d2_loss_gradcheck():
    b, d, h, w = 2, 3, 10, 10
    cfg = R2D2LossConfig(n_rep=4, r_pos=1, r_neg=3, query_ratio=1 / 8, distractor_ratio=1 / 8, nq=10)
    loss = R2D2Loss(cfg)
    flow = identity_flow(b, h, w, shift=(0.3, -0.2), dtype=torch.float64)
    flow[1, -2:] = float("nan")
    base = r2d2_outputs(b, d, h, w, 9, dtype=torch.float64)
    inputs = tuple(base[k].detach().clone().requires_grad_() for k in ("des", "det", "qlt"))
    other = r2d2_outputs(b, d, h, w, 10, dtype=torch.float64)
    des2 = other["des"].detach().clone().requires_grad_()
    det2 = other["det"].detach().clone().requires_grad_()

    def f(des1, det1, qlt1, des2_, det2_):
        o1 = dict(des=des1, det=det1, qlt=qlt1)
        o2 = dict(des=des2_, det=det2_, qlt=torch.ones_like(det2_))
        return loss(o1, o2, flow, step=500, generator=torch.Generator().manual_seed(0))[0]

    assert gradcheck(f, (*inputs, des2, det2), fast_mode=True)


def test_r2d2_rejects_bad_inputs():
    loss = R2D2Loss(R2D2LossConfig(n_rep=4, r_neg=3))
    out = r2d2_outputs(1, 4, 16, 16, 0)
    flow = identity_flow(1, 16, 16)
    coarse = dict(out, des=unit_map(1, 4, 2, 2, 0))
    with pytest.raises(ValueError, match="stride-1"):
        loss(coarse, out, flow, 0)
    with pytest.raises(ValueError, match="aflow"):
        loss(out, out, flow[:, :8], 0)
    with pytest.raises(ValueError, match="missing key"):
        loss({"des": out["des"]}, out, flow, 0)


# ---------------------------------------------------------------- DISK -------------------------------------------

def test_detection_probability_is_cell_softmax_times_acceptance():
    det = torch.rand(1, 1, 4, 6, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
    logp = detection_log_probability(det, 2)  # (1, 6 cells, 4)
    cell = det[0, 0, 2:4, 2:4].reshape(-1)  # cell (row 1, col 1) = index 4
    expected = torch.log(torch.softmax(cell, 0) * cell)
    assert_close(logp[0, 4], expected)
    assert gradcheck(lambda x: detection_log_probability(x, 2), (det.requires_grad_(),), fast_mode=True)


def test_proposals_lie_in_their_cells_and_acceptance_follows_k():
    g = torch.Generator().manual_seed(12)
    det = torch.rand(2, 1, 17, 24, generator=g)  # 17 rows: one partial row of cells is not sampled
    p = sample_proposals(det, 8, g)
    assert p.xy.shape == (2, 6, 2)
    cell = torch.arange(6)
    assert ((p.xy[..., 0] // 8) == cell % 3).all() and ((p.xy[..., 1] // 8) == cell // 3).all()
    assert sample_proposals(torch.ones(1, 1, 16, 16), 8, g).accepted.all()
    assert not sample_proposals(torch.zeros(1, 1, 16, 16), 8, g).accepted.any()


def test_rewards_follow_epsilon_and_correspondence():
    flow_a = torch.tensor([[10.0, 10.0], [float("nan"), float("nan")]])
    xy_b = torch.tensor([[12, 11], [20, 20]])
    r = match_rewards(flow_a, xy_b, rho_tp=1.0, rho_fp=0.25, epsilon=3.0)
    assert_close(r, torch.tensor([[1.0, -0.25], [0.0, 0.0]]))


def _tiny_pair(seed: int):
    g = torch.Generator().manual_seed(seed)
    des_a = F.normalize(torch.randn(3, 4, generator=g, dtype=torch.float64), dim=1)
    des_b = F.normalize(des_a + 0.8 * torch.randn(3, 4, generator=g, dtype=torch.float64), dim=1)
    logp_a = torch.log(torch.rand(3, generator=g, dtype=torch.float64))
    logp_b = torch.log(torch.rand(3, generator=g, dtype=torch.float64))
    return des_a, des_b, logp_a, logp_b


def test_disk_reward_sign_correct_matches_are_reinforced_false_ones_penalised():
    des_a, des_b, logp_a, logp_b = (t.requires_grad_() for t in _tiny_pair(13))
    # feature 0 matches feature 0 correctly; feature 1 only has false matches; feature 2 has no correspondence
    r = torch.tensor([[1.0, -0.2, -0.2], [-0.2, -0.2, -0.2], [0.0, 0.0, 0.0]], dtype=torch.float64)
    loss, _ = reinforce_loss(des_a, des_b, logp_a, logp_b, r, theta_M=5.0)
    g_logp_a, g_des_a = torch.autograd.grad(loss, (logp_a, des_a))
    assert g_logp_a[0] < 0  # descent raises the detection probability of a correctly matched feature
    assert g_logp_a[1] > 0  # ... and lowers that of a feature that only matches falsely (rho_fp > 0)
    assert g_logp_a[2] == 0  # no correspondence, no reward: its detection gets no gradient
    # (its descriptor still does: it competes in the backward softmax of eq. 9 with rewarded matches)

    def match_prob(step: float) -> torch.Tensor:
        d_a = F.normalize(des_a.detach() - step * g_des_a, dim=1)
        return match_log_probability(d_a, des_b.detach(), 5.0).exp()

    before, after = match_prob(0.0), match_prob(0.05)
    assert after[0, 0] > before[0, 0]  # the correct match becomes more likely
    assert after[1].sum() < before[1].sum()  # the false matches of feature 1 become less likely


def test_disk_detaching_makes_the_descriptor_gradient_that_of_the_expected_reward():
    des_a, des_b, logp_a, logp_b = _tiny_pair(14)
    des_a, des_b = des_a.requires_grad_(), des_b.requires_grad_()
    r = torch.tensor([[1.0, -0.3, -0.3], [-0.3, 1.0, -0.3], [-0.3, -0.3, -0.3]], dtype=torch.float64)
    theta = 5.0
    loss, _ = reinforce_loss(des_a, des_b, logp_a, logp_b, r, theta)
    g_detached = torch.autograd.grad(loss, (des_a, des_b))
    # eq. 12's gradient wrt descriptors is exactly that of -Σ P(i<->j|δ) R_ij
    expected_reward = -(match_log_probability(des_a, des_b, theta).exp() * r).sum()
    g_expected = torch.autograd.grad(expected_reward, (des_a, des_b))
    for a, b in zip(g_detached, g_expected):
        assert_close(a, b)
    # without detaching, the weight P would add its own gradient: a different one
    log_match = match_log_probability(des_a, des_b, theta)
    gamma = log_match + logp_a[:, None] + logp_b[None, :]
    not_detached = -(log_match.exp() * r * gamma).sum()
    g_not = torch.autograd.grad(not_detached, (des_a, des_b))
    assert (g_not[0] - g_detached[0]).abs().max() > 1e-3
    # the expected reward, the differentiable core of eq. 12, passes a float64 gradcheck
    assert gradcheck(lambda a, b: -(match_log_probability(a, b, theta).exp() * r).sum(), (des_a, des_b))


def test_disk_loss_end_to_end_on_a_perfect_pair():
    b, d, h, w = 2, 16, 12, 12
    des = unit_map(b, d, h, w, 15)
    out1 = dict(des=des.clone().requires_grad_(), det=torch.ones(b, 1, h, w).requires_grad_(),
                qlt=torch.ones(b, 1, h, w))
    out2 = dict(des=des.clone().requires_grad_(), det=torch.ones(b, 1, h, w).requires_grad_(),
                qlt=torch.ones(b, 1, h, w))
    flow = identity_flow(b, h, w)
    flow[1] = float("nan")  # the second pair has no correspondence: zero reward
    loss = DISKLoss(DISKLossConfig(h=1, epsilon=0.5, penalty_ramp_steps=100))
    total, terms = loss(out1, out2, flow, step=50, generator=torch.Generator().manual_seed(0))
    assert terms["n_accepted"] == h * w and terms["n_proposals"] == h * w
    assert terms["precision"] == 1.0 and terms["n_matches"] == h * w
    assert terms["expected_reward"] > 0
    assert terms["rho_fp"] == pytest.approx(0.0154 / 2) and terms["lambda_kp"] == pytest.approx(0.001 / 2)
    total.backward()
    assert torch.isfinite(out1["des"].grad).all() and out1["det"].grad.abs().sum() > 0
    with pytest.raises(ValueError, match="penalty magnitude"):
        DISKLossConfig(rho_fp=-0.25)
    with pytest.raises(ValueError, match="stride-1"):
        loss(dict(out1, des=unit_map(b, d, 3, 3, 0)), out2, flow, 0)


def test_correspondence_infonce_is_low_for_matching_descriptors_and_trains_them_only():
    d, h, w = 16, 10, 12
    des_b = unit_map(1, d, h, w, 3)[0]
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    xy_b = torch.stack((xs.reshape(-1), ys.reshape(-1)), -1).float()
    shift = torch.tensor([0.5, 0.0])  # bilinear: halfway between two pixels
    flow = xy_b[:40] + shift
    flow[-5:] = float("nan")  # no correspondence
    flow[-6] = torch.tensor([w + 3.0, 0.0])  # outside image 2
    sampled = F.normalize((des_b[:, ys.reshape(-1)[:40], xs.reshape(-1)[:40]]
                           + des_b[:, ys.reshape(-1)[:40], (xs.reshape(-1)[:40] + 1).clamp_max(w - 1)]).t(), dim=-1)
    matching = sampled.clone().requires_grad_()
    low = correspondence_infonce(matching, flow, des_b, 256, 0.05)
    unrelated = unit_map(1, d, 40, 1, 9)[0, :, :, 0].t()
    high = correspondence_infonce(unrelated, flow, des_b, 256, 0.05)
    assert float(low.detach()) < 0.05 < 1.0 < float(high)
    low.backward()
    assert torch.isfinite(matching.grad).all() and matching.grad[-6:].abs().sum() == 0  # unused rows: no gradient
    few = correspondence_infonce(matching, flow, des_b, 3, 0.05, torch.Generator().manual_seed(0))
    assert torch.isfinite(few)
    none = correspondence_infonce(matching[:2], torch.full((2, 2), float("nan")), des_b, 256, 0.05)
    assert float(none.detach()) == 0.0
    # inside the DISK loss: an extra term, off by default (eq. 10 exactly)
    b = 2
    des = unit_map(b, d, h, w, 15)
    outs = [dict(des=des.clone().requires_grad_(), det=torch.ones(b, 1, h, w), qlt=torch.ones(b, 1, h, w))
            for _ in range(2)]
    base, t0 = DISKLoss(DISKLossConfig(h=1))(outs[0], outs[1], identity_flow(b, h, w), 0,
                                              torch.Generator().manual_seed(0))
    both, t1 = DISKLoss(DISKLossConfig(h=1, nce_weight=0.5))(outs[0], outs[1], identity_flow(b, h, w), 0,
                                                              torch.Generator().manual_seed(0))
    assert "nce" not in t0 and 0 <= t1["nce"] < 1.0
    assert float(both.detach()) == pytest.approx(float(base.detach()) + 0.5 * t1["nce"], rel=1e-5, abs=1e-6)
    with pytest.raises(ValueError, match="nce_temperature"):
        DISKLossConfig(nce_temperature=0)
    # descriptor-only: no REINFORCE, the detection map held near a reference's
    only = DISKLoss(DISKLossConfig(h=1, nce_weight=1.0, reinforce_weight=0.0, anchor_weight=10.0))
    det = torch.full((b, 1, h, w), 0.5, requires_grad=True)
    outs = [dict(o, det=det) for o in outs]
    ref = torch.cat([det.detach(), det.detach()]) + 0.1
    total, t2 = only(outs[0], outs[1], identity_flow(b, h, w), 0, torch.Generator().manual_seed(0), reference=ref)
    assert t2["anchor"] == pytest.approx(0.01, rel=1e-4)
    assert float(total.detach()) == pytest.approx(t2["nce"] + 10.0 * 0.01, rel=1e-4)
    total.backward()
    assert_close(det.grad, torch.full_like(det, -2 * 10.0 * 0.1 * 2 / (2 * b * h * w)), atol=1e-7)
    with pytest.raises(ValueError, match="reference"):
        only(outs[0], outs[1], identity_flow(b, h, w), 0)
    with pytest.raises(ValueError, match="nothing trains"):
        DISKLossConfig(reinforce_weight=0.0)


def test_det_cells_ignores_partial_cells():
    det = torch.arange(5 * 7.0).view(1, 1, 5, 7)
    cells = det_cells(det, 2)
    assert cells.shape == (1, 6, 4)
    assert_close(cells[0, 4], torch.tensor([16.0, 17.0, 23.0, 24.0]))


# ---------------------------------------------------------------- distillation -----------------------------------

def _teacher(b, d, h, w, seed, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return dict(des=unit_map(b, d, h, w, seed, dtype), det=torch.rand(b, 1, h, w, generator=g, dtype=dtype),
                qlt=torch.rand(b, 1, h, w, generator=g, dtype=dtype))


def test_pooled_teacher_descriptors_are_normalised_cell_means():
    t = _teacher(1, 4, 16, 24, 16)["des"]
    pooled = pool_teacher_descriptors(t, (2, 3))
    manual = F.normalize(t[:, :, 8:16, 16:24].mean(dim=(2, 3)), dim=1)
    assert_close(pooled[:, :, 1, 2], manual)
    # a student that rounds partial cells up: the edge cell averages what it holds
    part = pool_teacher_descriptors(t[:, :, :, :20], (2, 3))
    assert_close(part[:, :, 0, 2], F.normalize(t[:, :, :8, 16:20].mean(dim=(2, 3)), dim=1))
    with pytest.raises(ValueError, match="cannot be pooled"):
        pool_teacher_descriptors(t, (5, 3))


def test_distillation_is_minimal_when_student_equals_teacher():
    teacher = _teacher(2, 8, 16, 16, 17)
    target_det = teacher["det"] * teacher["qlt"]
    student = dict(des=pool_teacher_descriptors(teacher["des"], (2, 2)).requires_grad_(),
                   det=target_det.clone().requires_grad_())
    loss = DistillLoss()
    total, terms = loss(student, teacher)
    assert terms["descriptor"] == pytest.approx(0.0, abs=1e-10)
    total.backward()
    assert student["det"].grad.abs().max() < 1e-6  # BCE's minimum over the student is at the target
    for delta in (-0.05, 0.05):
        moved = dict(des=student["des"].detach(), det=(target_det + delta).clamp(0.01, 0.99))
        assert loss(moved, teacher)[1]["detection"] > terms["detection"]
    other = dict(des=pool_teacher_descriptors(_teacher(2, 8, 16, 16, 18)["des"], (2, 2)), det=target_det)
    assert loss(other, teacher)[1]["descriptor"] > 0.5


def test_distillation_weights_have_the_multitask_gradients():
    teacher = _teacher(2, 8, 16, 16, 19)
    student = dict(des=unit_map(2, 8, 2, 2, 20), det=torch.rand(2, 1, 16, 16, generator=torch.Generator().manual_seed(21)))
    loss = DistillLoss()
    total, terms = loss(student, teacher)
    g1, g2 = torch.autograd.grad(total, (loss.w1, loss.w2))
    assert g1.item() == pytest.approx(1 - terms["descriptor"], rel=1e-5)  # d/dw1 of e^-w1 L1 + w1 at w1 = 0
    assert g2.item() == pytest.approx(1 - 2 * terms["detection"], rel=1e-5)
    with torch.no_grad():  # the weights' optimum: w1 = log L1, w2 = log 2 L2
        loss.w1.fill_(math.log(terms["descriptor"]))
        loss.w2.fill_(math.log(2 * terms["detection"]))
    total_opt, _ = loss(student, teacher)
    g1, g2 = torch.autograd.grad(total_opt, (loss.w1, loss.w2))
    assert abs(g1.item()) < 1e-5 and abs(g2.item()) < 1e-5
    assert total_opt.item() < total.item()
    # teacher is a target: no gradient flows into it
    t_req = {k: v.clone().requires_grad_() for k, v in teacher.items()}
    total_t, _ = loss(student, t_req)
    total_t.backward()
    assert all(v.grad is None for v in t_req.values())


def test_distillation_builds_from_its_strict_config_and_takes_the_trainer_call():
    from astrofeat.losses import DistillLossConfig

    loss = DistillLoss(load_config(DistillLossConfig, overrides=["w1_init=0.5"]))
    assert (loss.w1.item(), loss.w2.item()) == (0.5, 0.0)
    teacher = _teacher(1, 4, 16, 16, 25)
    student = dict(des=unit_map(1, 4, 2, 2, 26), det=torch.full((1, 1, 16, 16), 0.5))
    total, terms = loss(student, teacher, 123)
    assert terms["total"] == pytest.approx(math.exp(-0.5) * terms["descriptor"] + 2 * terms["detection"] + 0.5,
                                           rel=1e-6)


def test_distillation_gradcheck():
    teacher = _teacher(1, 3, 8, 8, 22, torch.float64)
    g = torch.Generator().manual_seed(23)
    des_s = unit_map(1, 3, 2, 2, 24, torch.float64).requires_grad_()
    det_s = (torch.rand(1, 1, 8, 8, generator=g, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    loss = DistillLoss().double()
    assert gradcheck(lambda ds, dt: loss(dict(des=ds, det=dt), teacher)[0], (des_s, det_s), fast_mode=True)
    with pytest.raises(ValueError, match="differ"):
        loss(dict(des=des_s, det=det_s[:, :, :4]), teacher)


def test_cell_targets_follow_the_teachers_cell_maxima():
    from astrofeat.losses import DistillLossConfig
    from astrofeat.losses.distill import cell_peaks, gather_at_peaks

    g = torch.Generator().manual_seed(30)
    teacher = _teacher(1, 4, 16, 16, 31)
    target = torch.zeros(1, 1, 16, 16)
    target[0, 0, 2, 5], target[0, 0, 9, 12], target[0, 0, 12, 3] = 0.98, 0.9, 0.2  # cells (0,0) (1,1) (1,0)
    teacher["det"], teacher["qlt"] = target, torch.ones_like(target)
    value, index = cell_peaks(target, 8)
    assert value.flatten().tolist() == pytest.approx([0.98, 0.0, 0.2, 0.9])
    assert index[0, 0, 0, 0].item() == 2 * 8 + 5 and index[0, 0, 1, 1].item() == 1 * 8 + 4
    peaks = gather_at_peaks(teacher["des"], index, 8)
    assert_close(peaks[0, :, 1, 1], F.normalize(teacher["des"][0, :, 9, 12], dim=0))

    loss = DistillLoss(DistillLossConfig(detection_target="cell", descriptor_target="peak"))
    des = peaks.clone()
    on_peak = dict(des=des, det=(target * 0.98 + 0.01))
    moved = dict(des=des, det=(torch.roll(target, shifts=(1, 2), dims=(2, 3)) * 0.98 + 0.01))
    flat = dict(des=des, det=torch.full_like(target, 0.3))
    t_on, t_moved, t_flat = (loss(s, teacher)[1] for s in (on_peak, moved, flat))
    assert t_on["descriptor"] == pytest.approx(0.0, abs=1e-10)
    assert t_on["detection"] < t_moved["detection"] and t_on["detection"] < t_flat["detection"]
    # trained on the cell target, a student's cell maximum passes the 0.5 threshold where the teacher's does
    det_logit = torch.zeros(1, 1, 16, 16, requires_grad=True)
    opt = torch.optim.Adam([det_logit], lr=0.1)
    for _ in range(200):
        opt.zero_grad()
        loss(dict(des=des, det=torch.sigmoid(det_logit)), teacher)[0].backward()
        opt.step()
    got = torch.sigmoid(det_logit).detach()
    assert got[0, 0, 2, 5] > 0.5 and got[0, 0, 9, 12] > 0.5 and got[0, 0, 8:, :8].max() < 0.5
    assert gradcheck(lambda dt: DistillLoss(DistillLossConfig(detection_target="cell")).double()(
        dict(des=des.double(), det=dt), {k: v.double() for k, v in teacher.items()})[0],
        (torch.rand(1, 1, 16, 16, generator=g, dtype=torch.float64) * 0.8 + 0.1).requires_grad_(), fast_mode=True)
    with pytest.raises(ValueError, match="detection_target"):
        DistillLossConfig(detection_target="cells")


def test_logodds_presence_and_odds_location_rank_cells_as_the_teacher():
    """location='odds' puts each cell's maximum at the teacher's peak; presence='logodds' gets nearer the teacher's
    odds than BCE among cells BCE calls alike (0.925 vs 0.985, odds 12 vs 66: inside or outside the top N)."""
    from astrofeat.losses import DistillLossConfig
    from astrofeat.losses.distill import LOGODDS_MAX, cell_peaks, gather_at_peaks, log_odds

    teacher = _teacher(1, 16, 16, 32, 42)
    target = torch.zeros(1, 1, 16, 32)
    peaks = {(3, 5): 0.925, (2, 9): 0.985, (12, 20): 0.6, (10, 30): 0.99}  # one per 8x8 cell
    for (r, c), v in peaks.items():
        target[0, 0, r, c] = v
    teacher["det"], teacher["qlt"] = target, torch.ones_like(target)
    t_max, t_idx = cell_peaks(target, 8)
    des = gather_at_peaks(teacher["des"], t_idx, 8).clone()
    errors = {}
    for presence in ("bce", "logodds"):
        loss = DistillLoss(DistillLossConfig(detection_target="cell", descriptor_target="peak",
                                             presence=presence, location="odds"))
        x = torch.zeros(1, 1, 16, 32, requires_grad=True)
        opt = torch.optim.Adam([x], lr=0.1)
        for _ in range(400):
            opt.zero_grad()
            loss(dict(des=des, det=1.0 - 1.0 / (1.0 + F.softplus(x))), teacher)[0].backward()  # eq. (1)
            opt.step()
        got = (1.0 - 1.0 / (1.0 + F.softplus(x))).detach()
        s_max, s_idx = cell_peaks(got, 8)
        assert torch.equal(s_idx[t_max >= 0.5], t_idx[t_max >= 0.5])  # the peak where the teacher's is
        held = t_max >= 0.5
        assert torch.equal(torch.argsort(s_max[held], descending=True), torch.argsort(t_max[held], descending=True))
        assert s_max[held].min() > s_max[~held].max()
        errors[presence] = (log_odds(s_max[held]) - log_odds(t_max[held]).clamp(max=LOGODDS_MAX)).abs().max()
    assert errors["logodds"] < errors["bce"]  # the log-odds regression gets nearer the teacher's odds
    assert gradcheck(lambda dt: DistillLoss(DistillLossConfig(detection_target="cell", presence="logodds",
                                                              location="odds")).double()(
        dict(des=des.double(), det=dt), {k: v.double() for k, v in teacher.items()})[0],
        (torch.rand(1, 1, 16, 32, dtype=torch.float64) * 0.8 + 0.1).requires_grad_(), fast_mode=True)
    with pytest.raises(ValueError, match="presence"):
        DistillLossConfig(presence="logodds")  # the pixel target has no cells
    with pytest.raises(ValueError, match="location"):
        DistillLossConfig(detection_target="cell", location="peak")


def test_location_top_asks_the_place_of_the_top_cells_only():
    """location_top keeps the location term to each image's best cells by the teacher's maximum: moving the
    student's place in a held cell outside that share leaves the loss alone, in one inside it does not."""
    from astrofeat.losses import DistillLossConfig
    from astrofeat.losses.distill import cell_detection_loss, cell_peaks

    target = torch.zeros(1, 1, 16, 32)
    for (r, c), v in {(3, 5): 0.99, (2, 9): 0.9, (12, 20): 0.7, (10, 30): 0.6}.items():  # one per 8x8 cell
        target[0, 0, r, c] = v
    t_max, t_idx = cell_peaks(target, 8)
    held = t_max >= 0.5
    student = torch.full((1, 1, 16, 32), 0.3)
    student[0, 0, 15, 23] = student[0, 0, 7, 7] = 0.6  # its maxima away from the teacher's peaks

    def loss(det, top):
        return cell_detection_loss(det, t_max, t_idx, held, 8, presence="logodds", location="odds", location_top=top)

    moved_low, moved_top = student.clone(), student.clone()  # the same maxima (presence unchanged), moved
    moved_low[0, 0, 15, 23], moved_low[0, 0, 12, 20] = 0.3, 0.6  # in the 0.7 cell, third of 8: not in the top 2/8
    moved_top[0, 0, 7, 7], moved_top[0, 0, 3, 5] = 0.3, 0.6  # in the 0.99 cell
    assert torch.allclose(loss(moved_low, 0.25), loss(student, 0.25))
    assert loss(moved_top, 0.25) < loss(student, 0.25) - 1e-3
    assert loss(moved_low, 1.0) < loss(student, 1.0) - 1e-3  # every held cell counts by default
    with pytest.raises(ValueError, match="location_top"):
        DistillLossConfig(detection_target="cell", location_top=0.0)
    with pytest.raises(ValueError, match="location_top"):
        DistillLossConfig(location_top=0.5)  # the pixel target has no cells


def test_bilinear_peak_sampling_reads_the_student_map_as_extraction_does():
    import numpy as np

    from astrofeat.extract.detect import sample_descriptors
    from astrofeat.losses.distill import sample_at_peaks

    g = torch.Generator().manual_seed(40)
    des_s = F.normalize(torch.randn(2, 8, 3, 4, generator=g), dim=1)
    index = torch.randint(0, 64, (2, 1, 3, 4), generator=g)
    got = sample_at_peaks(des_s, index, 8)
    for b in range(2):
        r, c = torch.meshgrid(torch.arange(3), torch.arange(4), indexing="ij")
        rows = (r * 8 + index[b, 0] // 8).flatten().numpy()
        cols = (c * 8 + index[b, 0] % 8).flatten().numpy()
        want = sample_descriptors(des_s[b].numpy(), np.stack([cols, rows], 1).astype(np.float64), 8)
        assert_close(got[b].reshape(8, -1).t(), torch.from_numpy(want), atol=1e-5)


def test_infonce_descriptor_term_prefers_the_own_teacher_descriptor():
    from astrofeat.losses import DistillLossConfig

    teacher = _teacher(1, 16, 32, 32, 41)
    target = torch.zeros(1, 1, 32, 32)
    for r, c in ((1, 2), (3, 12), (10, 20), (17, 5), (20, 30), (28, 9), (30, 25)):
        target[0, 0, r, c] = 0.95
    teacher["det"], teacher["qlt"] = target, torch.ones_like(target)
    from astrofeat.losses.distill import cell_peaks, gather_at_peaks

    peaks = gather_at_peaks(teacher["des"], cell_peaks(target, 8)[1], 8)
    det = target * 0.98 + 0.01
    cfg = DistillLossConfig(detection_target="cell", descriptor_target="peak", descriptor_cells="held",
                            descriptor_loss="infonce", temperature=0.1)
    loss = DistillLoss(cfg)
    same = loss(dict(des=peaks, det=det), teacher)[1]["descriptor"]
    shuffled = loss(dict(des=torch.roll(peaks, shifts=1, dims=3), det=det), teacher)[1]["descriptor"]
    assert same < shuffled
    # held-only L2: cells without a teacher keypoint do not count
    l2 = DistillLoss(DistillLossConfig(detection_target="cell", descriptor_target="peak", descriptor_cells="held"))
    noisy = peaks.clone()
    held = cell_peaks(target, 8)[0] >= 0.5
    noisy[~held.expand_as(noisy)] = F.normalize(torch.randn_like(noisy), dim=1)[~held.expand_as(noisy)]
    assert l2(dict(des=noisy, det=det), teacher)[1]["descriptor"] == pytest.approx(0.0, abs=1e-6)
    # trained with it, a student descriptor map learns to match its teacher's keypoints
    logits = torch.zeros_like(peaks).normal_(generator=torch.Generator().manual_seed(42)).requires_grad_()
    opt = torch.optim.Adam([logits], lr=0.05)
    for _ in range(100):
        opt.zero_grad()
        loss(dict(des=F.normalize(logits, dim=1), det=det), teacher)[0].backward()
        opt.step()
    s = F.normalize(logits.detach(), dim=1)[0].reshape(16, -1)[:, held.flatten()]
    t = peaks[0].reshape(16, -1)[:, held.flatten()]
    assert torch.equal((s.t() @ t).argmax(1), torch.arange(s.shape[1]))
    for bad in (dict(descriptor_loss="infonce"), dict(descriptor_sampling="bilinear"), dict(temperature=0.0),
                dict(descriptor_cells="some")):
        with pytest.raises(ValueError, match="loss.config"):
            DistillLossConfig(**bad)


@pytest.mark.parametrize("options", [dict(), dict(descriptor_sampling="bilinear", descriptor_cells="held",
                                                  descriptor_loss="infonce", temperature=0.1)])
def test_cell_targets_of_a_teacher_give_the_loss_of_its_maps(options):
    """A teacher bank stores teacher_cell_targets(); the loss from them equals the loss from the maps
    (values and gradients), also when stored at reduced precision and read back."""
    from astrofeat.losses import DistillLossConfig
    from astrofeat.losses.distill import teacher_cell_targets

    teacher = _teacher(2, 16, 32, 40, 51)
    teacher["det"] = (teacher["det"] > 0.7).float() * 0.9  # some cells hold a keypoint, some do not
    cfg = DistillLossConfig(detection_target="cell", descriptor_target="peak", **options)
    loss = DistillLoss(cfg)
    g = torch.Generator().manual_seed(5)
    des = F.normalize(torch.randn(2, 16, 4, 5, generator=g), dim=1).requires_grad_()
    det = torch.rand(2, 1, 32, 40, generator=g).requires_grad_()
    full, terms_full = loss(dict(des=des, det=det), teacher)
    ga = torch.autograd.grad(full, (des, det))
    targets = teacher_cell_targets(teacher, 8)
    assert targets["cell_max"].shape == (2, 1, 4, 5) and targets["cell_des"].shape == (2, 16, 4, 5)
    cells, terms_cells = loss(dict(des=des, det=det), targets)
    gb = torch.autograd.grad(cells, (des, det))
    assert terms_cells == pytest.approx(terms_full, rel=1e-6, abs=1e-7)
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b)
    stored = dict(cell_max=targets["cell_max"], cell_index=targets["cell_index"].to(torch.uint8),
                  cell_des=targets["cell_des"].half())
    assert loss(dict(des=des, det=det), stored)[1]["total"] == pytest.approx(terms_full["total"], rel=2e-3)
    with pytest.raises(ValueError, match="do not fit"):
        loss(dict(des=des[:, :, :3], det=det[:, :, :24]), targets)
    with pytest.raises(ValueError, match="serve only"):
        DistillLoss(DistillLossConfig())(dict(des=des, det=det), targets)


def test_batch_negatives_contrast_every_keypoint_of_the_batch():
    """With one image the two InfoNCE scopes agree; with two, the batch scope adds the other image's
    keypoints as negatives (a larger loss for the same descriptors) and refuses an L2 term."""
    from astrofeat.losses import DistillLossConfig
    from astrofeat.losses.distill import infonce_over_batch, infonce_per_image

    g = torch.Generator().manual_seed(8)
    s = F.normalize(torch.randn(2, 16, 4, 4, generator=g), dim=1)
    t = F.normalize(s + 0.3 * torch.randn(2, 16, 4, 4, generator=g), dim=1)
    held = torch.rand(2, 1, 4, 4, generator=g) > 0.3
    one = (s[:1], t[:1], held[:1], 0.1)
    assert float(infonce_over_batch(*one)) == pytest.approx(float(infonce_per_image(*one)), rel=1e-6)
    assert float(infonce_over_batch(s, t, held, 0.1)) > float(infonce_per_image(s, t, held, 0.1))
    # formed a few rows at a time (validation on whole images): the same loss and the same gradient
    s1, s2 = s.clone().requires_grad_(), s.clone().requires_grad_()
    whole, chunked = infonce_over_batch(s1, t, held, 0.1), infonce_over_batch(s2, t, held, 0.1, rows=3)
    assert float(chunked) == pytest.approx(float(whole), rel=1e-6)
    whole.backward()
    chunked.backward()
    torch.testing.assert_close(s2.grad, s1.grad, rtol=1e-5, atol=1e-7)
    cfg = DistillLossConfig(detection_target="cell", descriptor_target="peak", descriptor_cells="held",
                            descriptor_loss="infonce", descriptor_negatives="batch")
    assert cfg.descriptor_negatives == "batch"
    with pytest.raises(ValueError, match="descriptor_negatives"):
        DistillLossConfig(descriptor_negatives="batch")


def _field(b: int, d: int, h: int, w: int) -> torch.Tensor:
    """A smooth unit descriptor field of the normalised image coordinates (the same function at any size)."""
    ys = (torch.arange(h, dtype=torch.float64) + 0.5) / h
    xs = (torch.arange(w, dtype=torch.float64) + 0.5) / w
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    f = torch.stack([torch.cos(math.pi * (k % 3 + 1) * (x if k % 2 else y) / 2 + k) for k in range(d)])
    return F.normalize(f.float(), dim=0).expand(b, d, h, w).contiguous()


def test_scale_view_reads_the_teachers_peaks_where_the_resized_image_has_them():
    """peak_grid is size-free: a field of the normalised coordinates sampled at the peaks on a 4x coarser
    copy gives the values at the peaks of the full map; the view terms then equal the main ones for the
    unscaled view, are lower for a view that follows the image than for a shuffled one, and carry gradients."""
    from astrofeat.losses import DistillLossConfig
    from astrofeat.losses.distill import sample_at_peaks, teacher_cell_targets

    g = torch.Generator().manual_seed(11)
    index = torch.randint(0, 64, (1, 1, 8, 8), generator=g)
    fine, coarse = _field(1, 16, 64, 64), _field(1, 16, 16, 16)  # stride-1 and stride-4 maps of one image
    at_fine = sample_at_peaks(fine, index, 8)
    at_coarse = sample_at_peaks(coarse, index, 8)
    # (the clamped border cells beyond the outermost coarse pixel centres differ a little more)
    assert (at_fine * at_coarse).sum(1).min() > 0.995 and (at_fine * at_coarse).sum(1).mean() > 0.9995
    off = sample_at_peaks(torch.roll(coarse, shifts=1, dims=3), index, 8)  # one coarse pixel off
    assert (at_fine * off).sum(1).mean() < 0.995

    teacher = _teacher(2, 16, 64, 64, 12)
    teacher["des"] = _field(2, 16, 64, 64)
    teacher["det"] = (teacher["det"] > 0.8).float() * 0.95
    targets = teacher_cell_targets(teacher, 8)
    cfg = DistillLossConfig(detection_target="cell", descriptor_target="peak", descriptor_sampling="bilinear",
                            descriptor_cells="held", descriptor_loss="infonce", presence="logodds", location="odds",
                            scale_views=0.5)
    loss = DistillLoss(cfg)
    det = torch.rand(2, 1, 64, 64, generator=g)
    student = dict(des=F.interpolate(_field(2, 16, 64, 64), size=(8, 8), mode="area"), det=det)
    _, plain = loss(student, targets)
    assert "view_descriptor" not in plain
    _, same = loss(student, targets, view=student)
    assert same["view_descriptor"] == pytest.approx(plain["descriptor"], rel=1e-5)
    half = dict(des=F.normalize(F.interpolate(_field(2, 16, 64, 64), size=(4, 4), mode="area"), dim=1),
                det=F.interpolate(det, size=(32, 32), mode="bilinear", align_corners=False).requires_grad_())
    half["des"].requires_grad_()
    total, follows = loss(student, targets, view=half)
    rolled = dict(des=torch.roll(half["des"].detach(), shifts=(2, 2), dims=(2, 3)), det=half["det"].detach())
    _, shuffled = loss(student, targets, view=rolled)
    assert follows["view_descriptor"] < shuffled["view_descriptor"]
    assert follows["total"] > plain["total"]
    import dataclasses
    _, no_det = DistillLoss(dataclasses.replace(cfg, scale_detection=False))(student, targets, view=rolled)
    assert no_det["view_detection"] == pytest.approx(shuffled["view_detection"]) and no_det["total"] < shuffled["total"]
    # against the student's own descriptors: an unscaled view that is the student itself is the contrast's floor
    own = DistillLoss(dataclasses.replace(cfg, scale_target="student"))
    _, same_own = own(student, targets, view=student)
    _, rolled_own = own(student, targets, view=rolled)
    assert same_own["view_descriptor"] < rolled_own["view_descriptor"]
    assert same_own["view_descriptor"] != pytest.approx(same["view_descriptor"])
    total.backward()
    assert half["des"].grad.abs().sum() > 0 and half["det"].grad.abs().sum() > 0
    with pytest.raises(ValueError, match="scale_target"):
        DistillLossConfig(scale_target="other")
    for bad in (dict(scale_views=1.5), dict(scale_views=0.5), dict(scale_views=-0.1)):
        with pytest.raises(ValueError, match="scale_views"):
            DistillLossConfig(**bad)


def test_descriptor_jitter_reads_the_map_near_the_peak_only():
    """descriptor_jitter=j: the student's map is read within j pixels of each peak: a constant map reads the
    same as without jitter, a varying one differently."""
    from astrofeat.losses import DistillLossConfig
    from astrofeat.losses.distill import sample_at_peaks

    torch.manual_seed(0)
    index = torch.full((1, 1, 4, 4), 3 * 8 + 3)  # every cell's peak at its pixel (3, 3): centre is (3.5, 3.5)
    flat = F.normalize(torch.randn(1, 8, 1, 1), dim=1).expand(1, 8, 4, 4).contiguous()
    assert torch.allclose(sample_at_peaks(flat, index, 8, jitter=2.0), sample_at_peaks(flat, index, 8), atol=1e-6)
    varied = F.normalize(torch.randn(1, 8, 4, 4), dim=1)
    a, b = sample_at_peaks(varied, index, 8, jitter=2.0), sample_at_peaks(varied, index, 8)
    assert 1e-4 < float((a - b).abs().max()) < 1.0
    with pytest.raises(ValueError, match="descriptor_jitter"):
        DistillLossConfig(descriptor_jitter=-1.0)
    with pytest.raises(ValueError, match="descriptor_jitter"):
        DistillLossConfig(descriptor_jitter=2.0, descriptor_sampling="cell")


def test_shifted_view_is_read_at_the_moved_peaks():
    """shift_views: a view translated by whole pixels (train/loop.py shift_image) read with the offset the trainer
    passes gives the original's descriptors at the peaks; without the offset it does not. The option needs a
    scale view."""
    from astrofeat.losses import DistillLossConfig
    from astrofeat.losses.distill import sample_at_peaks
    from astrofeat.train.loop import shift_image

    torch.manual_seed(0)
    dot = torch.zeros(1, 1, 6, 7)
    dot[0, 0, 2, 3] = 1.0
    assert shift_image(dot, 2, -1)[0, 0, 1, 5] == 1.0 and shift_image(dot, 2, -1).sum() == 1.0
    des = F.normalize(torch.randn(1, 8, 32, 32), dim=1)  # a stride-1 map: 4 x 4 cells of 8 px
    index = torch.randint(0, 64, (1, 1, 4, 4))
    index[:, :, 0, :] = 4 * 8 + 4  # keep the peaks 3+ px inside the image, where no edge is replicated
    index[:, :, -1, :] = 3 * 8 + 3
    index[:, :, :, 0] = 3 * 8 + 4
    index[:, :, :, -1] = 4 * 8 + 3
    dx, dy = 3, -2
    moved = shift_image(des, dx, dy)
    offset = torch.tensor([2.0 * dx / 32, 2.0 * dy / 32])
    want = sample_at_peaks(des, index, 8)
    assert torch.allclose(sample_at_peaks(moved, index, 8, offset=offset), want, atol=1e-5)
    assert not torch.allclose(sample_at_peaks(moved, index, 8), want, atol=1e-2)
    with pytest.raises(ValueError, match="shift_views"):
        DistillLossConfig(detection_target="cell", descriptor_target="peak", descriptor_sampling="bilinear",
                          descriptor_cells="held", descriptor_loss="infonce", shift_views=4)
