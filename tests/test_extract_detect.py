"""Sparse extraction from dense maps: NMS, threshold, budget, descriptor sampling, pyramid."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from astrofeat.extract.config import DetectConfig
from astrofeat.extract.detect import (DenseExtractor, feature_budget, nms_candidates, pyramid_levels,
                                   sample_descriptors)


def _blob(shape, x, y, height, sigma=1.0):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return height * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma ** 2))


def test_feature_budget_is_a_thousandth_of_the_pixels():
    assert feature_budget(512, 512) == 262
    assert feature_budget(512, 512, max_features=100) == 100
    assert feature_budget(10, 10) == 1


def test_nms_keeps_thresholded_maxima_ranked_by_det_times_qlt():
    shape = (64, 64)
    det = np.maximum.reduce([_blob(shape, 20, 30, 0.9), _blob(shape, 40, 12, 0.8), _blob(shape, 45, 45, 0.95),
                             _blob(shape, 30, 50, 0.4),  # under the 0.5 detection threshold
                             _blob(shape, 3, 3, 1.0)])  # inside the border margin
    qlt = np.ones(shape)
    qlt[40:50, 40:50] = 0.5  # the strongest detection has low reliability -> ranked last
    xy, sc = nms_candidates(det, qlt, threshold=0.5, border=8)
    assert xy.tolist() == [[20, 30], [40, 12], [45, 45]]
    np.testing.assert_allclose(sc, [0.9, 0.8, 0.475], rtol=1e-6)
    xy2, _ = nms_candidates(det, qlt, threshold=0.5, border=8, max_candidates=2)
    assert xy2.tolist() == [[20, 30], [40, 12]]


def test_threshold_applies_to_the_raw_detection_not_the_smoothed_map():
    # a one-pixel peak (R2D2-like) averages to 1/9 but its detection output is 1.0
    det = np.zeros((32, 32), np.float32)
    det[16, 10] = 1.0
    xy, sc = nms_candidates(det, np.ones_like(det), threshold=0.5, border=4)
    assert xy.tolist() == [[10, 16]] and sc.tolist() == [1.0]


def test_nms_rejects_mismatched_maps():
    with pytest.raises(ValueError, match="det and qlt"):
        nms_candidates(np.zeros((8, 8)), np.zeros((8, 9)))


def test_stride8_descriptors_follow_the_pixel_centre_convention():
    # cell k of a stride-8 map covers pixels 8k..8k+7, centre 8k + 3.5: a map holding the cell centres
    # sampled bilinearly returns the pixel coordinate itself (up to the common normalisation)
    hs, ws = 6, 8
    cx = (8 * np.arange(ws) + 3.5)[None, :].repeat(hs, 0)
    cy = (8 * np.arange(hs) + 3.5)[:, None].repeat(ws, 1)
    des = np.stack([cx, cy, np.full_like(cx, 1000.0)])
    xy = np.array([[3.5, 3.5], [10.0, 17.0], [21.25, 30.75], [51.5, 39.5]])
    d = sample_descriptors(des, xy, stride=8)
    np.testing.assert_allclose(d[:, 0] / d[:, 2] * 1000, xy[:, 0], atol=1e-3)
    np.testing.assert_allclose(d[:, 1] / d[:, 2] * 1000, xy[:, 1], atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)


def test_stride1_sampling_at_integer_pixels_is_a_lookup():
    rng = np.random.default_rng(0)
    des = rng.normal(size=(16, 20, 30)).astype(np.float32)
    xy = np.array([[0, 0], [29, 19], [7, 11]])
    d = sample_descriptors(des, xy, stride=1)
    ref = des[:, xy[:, 1], xy[:, 0]].T
    np.testing.assert_allclose(d, ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-6)


def test_pyramid_has_four_levels_per_octave_rounded_to_the_size_multiple():
    levels = pyramid_levels(512, 512, DetectConfig(min_size=128), size_multiple=8)
    assert len(levels) == 9  # 512 .. 128, k = 2^(1/4)
    assert all(lv.width % 8 == 0 and lv.height % 8 == 0 for lv in levels)
    np.testing.assert_allclose([lv.scale for lv in levels], 2 ** (np.arange(9) / 4), rtol=0.02)
    assert (levels[0].width, levels[-1].width) == (512, 128)
    single = pyramid_levels(500, 300, DetectConfig(pyramid=False), size_multiple=16)
    assert [(lv.width, lv.height) for lv in single] == [(496, 304)]
    capped = pyramid_levels(2048, 2048, DetectConfig(max_size=1024, min_size=512), 8)
    assert max(lv.width for lv in capped) <= 1024 and min(lv.width for lv in capped) >= 512
    # level -> input coordinates keep pixel centres: the centre of a half-size image maps to the centre
    half = pyramid_levels(64, 64, DetectConfig(pyramid=False, max_scale=0.5), 1)[0]
    np.testing.assert_allclose(half.to_input(np.array([[15.5, 15.5]])), [[31.5, 31.5]])


class DotNet(nn.Module):
    """A network whose detection map is the input image and whose stride-8 descriptors encode the cell:
    bright dots in the image are exactly the keypoints."""

    stride = 8
    size_multiple = 8

    def __init__(self):
        super().__init__()
        self.dummy = nn.Parameter(torch.zeros(1))

    def forward(self, x):
        b, _, h, w = x.shape
        gy, gx = torch.meshgrid(torch.arange(h // 8), torch.arange(w // 8), indexing="ij")
        des = torch.stack([gx.float() + 1, gy.float() + 1, torch.ones_like(gx, dtype=torch.float)])[None]
        return {"des": nn.functional.normalize(des.expand(b, -1, -1, -1), dim=1), "det": x.clamp(0, 1),
                "qlt": torch.ones_like(x)}


def test_dense_extractor_finds_the_dots_at_single_scale():
    img = np.zeros((128, 128), np.float32)
    dots = [(30, 40), (70, 90), (100, 25)]
    for i, (x, y) in enumerate(dots):
        img += _blob(img.shape, x, y, 0.9 - 0.1 * i, sigma=1.5).astype(np.float32)
    ex = DenseExtractor(DotNet(), DetectConfig(pyramid=False, max_features=10))
    f = ex.extract(img)
    assert f.keypoints.tolist() == [list(map(float, d)) for d in dots]
    np.testing.assert_allclose(f.scales, 1.0)
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-6)
    cfg = ex.config()
    assert cfg["stride"] == 8 and cfg["detect"]["pyramid"] is False and len(cfg["weights_sha256"]) == 64


def test_extractor_config_names_settings_that_hold_no_weights(tmp_path):
    """LAFE's desc_blur changes the features but no weight: the extractor's config (the feature cache's key)
    tells the two apart, so cached features of one are refused for the other."""
    from dataclasses import replace

    from astrofeat.extract.feature_file import FeatureCacheError, FeatureFile
    from astrofeat.models.registry import build

    plain = build("lafe").eval()
    blurred = build("lafe", replace(plain.config, desc_blur=0.125)).eval()
    blurred.load_state_dict(plain.state_dict())
    a, b = DenseExtractor(plain, DetectConfig(pyramid=False)), DenseExtractor(blurred, DetectConfig(pyramid=False))
    assert a.config()["weights_sha256"] == b.config()["weights_sha256"]
    assert a.config()["model_config"]["desc_blur"] == 0.0 and b.config()["model_config"]["desc_blur"] == 0.125
    with FeatureFile(tmp_path / "f.h5", a.config()):
        pass
    with pytest.raises(FeatureCacheError, match="another configuration"):
        FeatureFile(tmp_path / "f.h5", b.config())


def test_dense_extractor_pyramid_keeps_scales_and_the_budget():
    rng = np.random.default_rng(1)
    img = np.zeros((256, 256), np.float32)
    for x, y in rng.integers(24, 232, size=(120, 2)):
        img += _blob(img.shape, x, y, rng.uniform(0.6, 1.0), sigma=3.0).astype(np.float32)
    img = np.clip(img, 0, 1)
    ex = DenseExtractor(DotNet(), DetectConfig(pyramid=True, min_size=128))
    f = ex.extract(img)
    assert len(f) == feature_budget(256, 256) == 66
    assert f.extra["levels"] == 5 and len(np.unique(f.scales)) > 1
    assert np.all(np.diff(f.scores) <= 1e-7)  # ranked by det * qlt over every level
    assert f.keypoints.min() >= 0 and f.keypoints.max() <= 255


def test_dense_extractor_rejects_maps_of_the_wrong_size():
    class Bad(DotNet):
        def forward(self, x):
            out = super().forward(x)
            out["det"] = out["det"][..., :-1]
            return out

    with pytest.raises(ValueError, match="do not match"):
        DenseExtractor(Bad(), DetectConfig(pyramid=False)).extract(np.zeros((64, 64), np.float32))
