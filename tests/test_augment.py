"""Augmentation of sec. III-C and H_rnd of eq. 14: exact flows through every step, distributions."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy import stats

from astrofeat.data.augment import (AugmentConfig, PairAugmenter, SingleImageAugmenter, best_window, random_window,
                                    relative_scale, resize_crop, sample_flow, synthetic_pair, validation_pair,
                                    validation_single)
from astrofeat.dataset.homography import (apply_homography, flip_matrix, h_rnd, homography_flow, pixel_grid,
                                          random_homography, sample_h_rnd_params, scale_matrix, translation_matrix,
                                          warp_image)


def smooth_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    return ((img - img.min()) / (img.max() - img.min())).astype(np.float32)


def ramp(h: int, w: int) -> np.ndarray:
    """A linear image: bilinear resampling reproduces it exactly, so image maps can be checked exactly."""
    g = pixel_grid(h, w)
    return (0.002 * g[..., 0] + 0.003 * g[..., 1] + 0.1).astype(np.float32)


def test_scale_matrix_is_cv2_resize_mapping():
    img = ramp(40, 60)
    out = cv2.resize(img, (90, 60), interpolation=cv2.INTER_LINEAR)  # x1.5 upscale
    src = apply_homography(np.linalg.inv(scale_matrix((60, 40), (90, 60))), pixel_grid(60, 90))
    expect = 0.002 * src[..., 0] + 0.003 * src[..., 1] + 0.1
    inner = (slice(2, -2), slice(2, -2))  # cv2 clamps at the border
    assert np.abs(out[inner] - expect[inner]).max() < 1e-5


@pytest.mark.parametrize("flip", [False, True])
def test_resize_crop_matches_its_matrix(flip):
    img = ramp(50, 70)
    size, off, c = (105, 75), (20, -4), 48  # upscale 1.5, window sticks out at the top
    out = resize_crop(img, size, off, c, flip)
    A = (flip_matrix(c) if flip else np.eye(3)) @ translation_matrix(-off[0], -off[1]) @ scale_matrix((70, 50), size)
    src = apply_homography(np.linalg.inv(A), pixel_grid(c, c))
    expect = 0.002 * src[..., 0] + 0.003 * src[..., 1] + 0.1
    rows = np.arange(c) + off[1]
    inside = (rows >= 2) & (rows < size[1] - 2)
    assert np.abs(out[inside][:, 2:-2] - expect[inside][:, 2:-2]).max() < 1e-5
    assert (out[~(rows >= 0)] == 0).all()  # padding is black


def test_homography_flow_and_warp_agree():
    rng = np.random.default_rng(1)
    img = smooth_texture(rng, 120, 160)
    H = random_homography(rng, 160, 120, 15.0, 0.5)
    warped = warp_image(img, H, (120, 160))
    flow = homography_flow(H, (120, 160), (120, 160))
    ok = np.isfinite(flow).all(-1)
    exact = apply_homography(H, pixel_grid(120, 160))
    assert np.abs(flow[ok] - exact[ok]).max() < 1e-3
    back = cv2.remap(warped, flow[..., 0].copy(), flow[..., 1].copy(), cv2.INTER_LINEAR)
    interior = ok & (cv2.erode(ok.astype(np.uint8), np.ones((7, 7))) > 0)
    assert np.abs(back - img)[interior].mean() < 0.01


def test_sample_flow_bilinear_and_invalid_neighbours():
    flow = np.zeros((4, 5, 2), np.float32)
    flow[..., 0] = np.arange(5)[None, :] * 2.0
    flow[..., 1] = np.arange(4)[:, None] * 3.0
    flow[0, 4] = np.nan
    pts = np.array([[1.5, 2.25], [3.0, 0.0], [3.5, 0.0], [-0.2, 1.0], [np.nan, 1.0]])
    out = sample_flow(flow, pts)
    np.testing.assert_allclose(out[0], [3.0, 6.75])
    np.testing.assert_allclose(out[1], [6.0, 0.0])  # on a pixel: its NaN neighbour has zero weight
    assert np.isnan(out[2:]).all()


def test_relative_scale_of_a_similarity():
    s, phi = 0.7, math.radians(25)
    H = np.array([[s * math.cos(phi), -s * math.sin(phi), 30], [s * math.sin(phi), s * math.cos(phi), 5], [0, 0, 1]])
    flow = homography_flow(H, (100, 100), (200, 200))
    assert relative_scale(flow) == pytest.approx(s, rel=1e-4)


def _known_pair(seed: int, size=(150, 200)):
    rng = np.random.default_rng(seed)
    h, w = size
    img = smooth_texture(rng, h, w)
    H = random_homography(rng, w, h, 15.0, 0.4)
    H = np.diag([0.8, 0.8, 1.0]) @ H  # image 2 at 0.8x scale: step 2 has something to undo
    shape2 = (int(h * 0.8) + 1, int(w * 0.8) + 1)
    return img, warp_image(img, H, shape2), homography_flow(H, (h, w), shape2), H


def test_pair_scale_range_leaves_a_scale_change_and_is_off_by_default():
    """scale_range = 1 is the paper's pipeline, draw for draw; scale_range = 2 leaves the pair a relative scale
    spread over [1/2, 2] (times step 2's [k^-1/2, k^1/2]), and the flow still maps crop 1 onto crop 2."""
    cfg = AugmentConfig(min_edge=96, max_edge=192, noise=0.0, gain=1.0)
    scales = []
    for seed in range(12):
        img1, img2, flow, H = _known_pair(seed)
        paper = PairAugmenter(cfg, 64)(img1, img2, flow, np.random.default_rng(seed))
        same = PairAugmenter(cfg, 64, 1.0)(img1, img2, flow, np.random.default_rng(seed))
        np.testing.assert_array_equal(paper.aflow, same.aflow)
        out = PairAugmenter(cfg, 64, 2.0)(img1, img2, flow, np.random.default_rng(seed))
        composed = out.A2 @ H @ np.linalg.inv(out.A1)
        ok = np.isfinite(out.aflow).all(-1)
        if ok.mean() < 0.05:
            continue
        assert np.abs(out.aflow[ok] - apply_homography(composed, pixel_grid(64, 64))[ok]).max() < 2e-3
        scales.append(relative_scale(np.where(ok[..., None], out.aflow, np.nan)))
    k = cfg.pyramid_k ** 0.5
    assert len(scales) >= 8 and all(1 / (2 * k) - 0.01 <= r <= 2 * k + 0.01 for r in scales)
    assert min(scales) < 0.8 and max(scales) > 1.25
    with pytest.raises(ValueError, match="scale_range"):
        PairAugmenter(cfg, 64, 0.5)


def test_pair_pipeline_flow_equals_composed_mapping():
    """aflow(p) == A2 H A1^-1 p through scaling, relative scaling, both crops and the flip."""
    cfg = AugmentConfig(min_edge=96, max_edge=192, noise=0.0, gain=1.0)
    aug = PairAugmenter(cfg, 64)
    flips = set()
    for seed in range(8):
        img1, img2, flow, H = _known_pair(seed)
        out = aug(img1, img2, flow, np.random.default_rng(100 + seed))
        composed = out.A2 @ H @ np.linalg.inv(out.A1)
        expect = apply_homography(composed, pixel_grid(64, 64))
        ok = np.isfinite(out.aflow).all(-1)
        assert ok.mean() > 0.3, "crops must share correspondences"
        assert np.abs(out.aflow[ok] - expect[ok]).max() < 2e-3
        # every pixel whose composed target lies well inside crop 2 (and comes from inside image 1) is valid
        src = apply_homography(np.linalg.inv(out.A1), pixel_grid(64, 64))
        inside2 = (expect >= 1).all(-1) & (expect <= 62).all(-1)
        src_ok = np.isfinite(sample_flow(flow, src)).all(-1)
        assert (ok | ~(inside2 & src_ok)).all()
        # images and flow agree: crop 2 sampled at aflow reproduces crop 1
        back = cv2.remap(out.image2, out.aflow[..., 0].copy(), out.aflow[..., 1].copy(), cv2.INTER_LINEAR)
        assert np.abs(back - out.image1)[ok].mean() < 0.03
        # step 2: the remaining scale difference lies in [k^-1/2, k^1/2]
        k_rnd = relative_scale(np.where(ok[..., None], out.aflow, np.nan))
        assert cfg.pyramid_k ** -0.5 - 0.01 <= k_rnd <= cfg.pyramid_k ** 0.5 + 0.01
        # step 1: image 1's shortest edge was scaled into [min_edge, max_edge]
        s1 = out.A1[1, 1] * (-1 if out.A1[0, 0] < 0 else 1)
        assert 96 - 1 <= abs(s1) * 150 <= 192 + 1
        flips.add(bool(out.A1[0, 0] < 0))
        assert (out.A1[0, 0] < 0) == (out.A2[0, 0] < 0), "the flip is joint"
    assert flips == {True, False}


def test_photometric_steps():
    img1, img2, flow, _ = _known_pair(3)
    base = AugmentConfig(min_edge=96, max_edge=160, noise=0.0, gain=1.0)
    clean = PairAugmenter(base, 64)(img1, img2, flow, np.random.default_rng(5))
    noisy = PairAugmenter(AugmentConfig(min_edge=96, max_edge=160, noise=0.05, gain=1.0), 64)(
        img1, img2, flow, np.random.default_rng(5))
    d = noisy.image1 - clean.image1
    assert 0 < np.abs(d).max() <= 0.05 + 1e-6
    np.testing.assert_array_equal(noisy.aflow, clean.aflow)  # same geometry from the same seed
    gained = PairAugmenter(AugmentConfig(min_edge=96, max_edge=160, noise=0.0, gain=2.0), 64)(
        img1, img2, flow, np.random.default_rng(5))
    np.testing.assert_array_equal(gained.image1, clean.image1)  # the gain is image 2's only
    m = (clean.image2 > 0.05) & (gained.image2 < 0.99)
    g = gained.image2[m] / clean.image2[m]
    assert g.std() < 1e-3 and 0.5 - 1e-3 <= g.mean() <= 2.0 + 1e-3


def test_crop_windows():
    hist = np.zeros((40, 50))
    hist[30:36, 40:46] = 1.0
    x, y = best_window(hist, 16)
    assert x <= 40 and x + 16 >= 46 and y <= 30 and y + 16 >= 36
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y = random_window(hist, 16, rng)  # only windows overlapping the mass can be drawn
        assert x + 16 > 40 and x <= 45 and y + 16 > 30 and y <= 35
    # a side shorter than the crop: the window sticks out and still covers the mass
    x, y = best_window(np.ones((10, 10)), 16)
    assert -6 <= x <= 0 and -6 <= y <= 0


def test_h_rnd_distribution():
    """Eq. 14: signed phi^2 ~ U(-lr^2, lr^2); p^2 ~ U(0, lp^2) (p >= 0) or U(0, (1/(1+lp) - 1)^2) (p < 0)."""
    rng = np.random.default_rng(0)
    lr, lp = 17.4, 0.701
    s = np.array([sample_h_rnd_params(rng, lr, lp) for _ in range(4000)])
    phi, p = s[:, 0], s[:, 1:].ravel()
    assert np.abs(phi).max() <= lr
    assert stats.kstest(np.sign(phi) * phi ** 2, stats.uniform(-lr ** 2, 2 * lr ** 2).cdf).pvalue > 1e-3
    pos, neg = p[p >= 0], p[p < 0]
    assert abs(len(pos) / len(p) - 0.5) < 0.03
    neg_max = 1 - 1 / (1 + lp)
    assert pos.max() <= lp and neg.min() >= -neg_max
    assert stats.kstest(pos ** 2, stats.uniform(0, lp ** 2).cdf).pvalue > 1e-3
    assert stats.kstest(neg ** 2, stats.uniform(0, neg_max ** 2).cdf).pvalue > 1e-3


def test_h_rnd_matrix():
    w, h = 200, 100
    H = h_rnd(0.0, 0.5, 0.0, w, h)
    np.testing.assert_allclose(apply_homography(H, np.array([w, 0.0])), [w / 1.5, 0.0])  # far edge shrinks 1/(1+p)
    R = h_rnd(90.0, 0.0, 0.0, w, h)
    np.testing.assert_allclose(apply_homography(R, np.array([1.0, 0.0])), [0.0, 1.0], atol=1e-12)
    Hc = random_homography(np.random.default_rng(2), w, h, 20.0, 0.7)
    np.testing.assert_allclose(apply_homography(Hc, np.array([(w - 1) / 2, (h - 1) / 2])), [(w - 1) / 2, (h - 1) / 2])


def test_synthetic_pair_feeds_the_pipeline():
    rng = np.random.default_rng(4)
    img = smooth_texture(rng, 128, 128)
    img2, flow, H = synthetic_pair(img, rng, AugmentConfig(rotation_deg=20, projection=0.2))
    ok = np.isfinite(flow).all(-1)
    np.testing.assert_allclose(flow[ok], apply_homography(H, pixel_grid(128, 128))[ok], atol=1e-3)
    out = PairAugmenter(AugmentConfig(min_edge=96, max_edge=128), 64)(img, img2, flow, rng)
    assert out.image1.shape == out.image2.shape == (64, 64) and out.aflow.shape == (64, 64, 2)
    assert 0 <= out.image2.min() and out.image2.max() <= 1


def test_validation_pair_is_deterministic_and_maximises_overlap():
    img1, img2, flow, H = _known_pair(6, size=(300, 300))
    cfg = AugmentConfig(min_edge=96, max_edge=128)
    a = validation_pair(img1, img2, flow, cfg, 96)
    b = validation_pair(img1, img2, flow, cfg, 96)
    np.testing.assert_array_equal(a.image1, b.image1)
    np.testing.assert_array_equal(a.aflow, b.aflow)
    assert np.isfinite(a.aflow).all(-1).mean() > 0.8  # a 300 px image shrunk to 128: crops nearly overlap
    expect = apply_homography(a.A2 @ H @ np.linalg.inv(a.A1), pixel_grid(96, 96))
    ok = np.isfinite(a.aflow).all(-1)
    assert np.abs(a.aflow[ok] - expect[ok]).max() < 2e-3


def test_single_image_pipeline():
    rng = np.random.default_rng(7)
    img = smooth_texture(rng, 160, 200)
    same = SingleImageAugmenter(AugmentConfig(min_edge=64, max_edge=128, gain=1.3), 64)(img, rng)
    assert same.teacher.shape == (64, 64)
    np.testing.assert_array_equal(same.teacher, same.student)  # no student-only augmentation
    st = SingleImageAugmenter(AugmentConfig(min_edge=64, max_edge=128, student_gain=1.3, student_noise=0.01), 64)
    out = st(img, np.random.default_rng(8))
    d = out.student - out.teacher
    assert np.abs(d).max() > 0 and 0 <= out.student.min() and out.student.max() <= 1
    v = validation_single(img, AugmentConfig(min_edge=64, max_edge=100), 64)
    # shortest edge 160 -> 100 (clamped), central 64 x 64 crop
    full = cv2.resize(img, (125, 100), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(v, full[18:82, 30:94], atol=1e-6)


def test_bad_input_is_named():
    img = np.zeros((32, 32), np.float32)
    with pytest.raises(ValueError, match="flow"):
        PairAugmenter(AugmentConfig(min_edge=16, max_edge=32), 16)(img, img, np.zeros((16, 16, 2), np.float32),
                                                                  np.random.default_rng(0))
    with pytest.raises(ValueError, match="projection"):
        AugmentConfig(projection=1.5).check()


def test_student_gamma_raises_the_copy_to_a_power_in_range_and_is_off_by_default():
    """``student_gamma``: the student's copy is ``teacher ** g`` with ``ln g ~ U(-ln l, ln l)`` (gain and noise off
    here, so the copy is exactly a power of the crop); off (1.0), the copy of a gain-only config is the same
    draw for draw as before the setting existed."""
    from astrofeat.data.augment import _photometric, student_view

    rng = np.random.default_rng(0)
    crop = rng.uniform(0.05, 0.95, (16, 16)).astype(np.float32)
    cfg = AugmentConfig(student_gamma=1.5)
    exps = []
    for seed in range(200):
        out = student_view(crop, np.random.default_rng(seed), cfg)
        g = np.log(out) / np.log(crop)
        assert np.allclose(g, g.flat[0], rtol=1e-4)  # one power for the whole copy
        exps.append(float(g.flat[0]))
    assert 1 / 1.5 - 1e-4 <= min(exps) < 0.75 and 1.35 < max(exps) <= 1.5 + 1e-4
    assert stats.kstest(np.log(exps), stats.uniform(-math.log(1.5), 2 * math.log(1.5)).cdf).pvalue > 0.01
    off = AugmentConfig(student_gain=1.3)
    np.testing.assert_array_equal(student_view(crop, np.random.default_rng(5), off),
                                  _photometric(crop.copy(), np.random.default_rng(5), 0.0, 1.3))
    with pytest.raises(ValueError, match="student_gamma"):
        AugmentConfig(student_gamma=0.8).check()
