"""Typed settings of the evaluation protocol (sec. III-D, V-B). Every field is documented in
docs/evaluation.md; ``astrofeat evaluate`` accepts any of them as a ``section.key=value`` override.
Detection and matching settings belong to the feature runtime (:mod:`astrofeat.extract.config`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from astrofeat.dataset.format import LIGHT_EASY_ALPHA_DEG, LIGHT_EASY_BETA_DEG
from astrofeat.extract.config import DetectConfig, MatchConfig


@dataclass
class MetricsConfig:
    correct_px: float = 5.0  # a match is correct within this distance of the ground truth (sec. III-D)


@dataclass
class PoseConfig:
    """Pose estimation from matches and 3D points of image 1 (sec. V-B)."""

    enabled: bool = True
    ransac_px: float = 5.0
    gt_ransac_px: float = 0.75
    min_inliers: int = 12  # fewer inliers under ransac_px -> failure
    max_orientation_error_deg: float = 20.0  # larger -> failure
    ransac_iterations: int = 10000
    ransac_confidence: float = 0.9999
    # classic RANSAC with the AP3P minimal solver; True = OpenCV's USAC (MAGSAC++), which in OpenCV 5.1
    # converged to poses 20-70 deg off on narrow-FOV (NEAR MSI) Eros renders where classic RANSAC is right
    usac: bool = False
    loss_scale_px: float = 1.0  # delta of the pseudo-Huber loss of the pose-only bundle adjustment, pixels
    gt_max_points: int = 20000  # ground truth: subsample when more correspondences than this ...
    gt_target_points: int = 10000  # ... by taking every k = floor(n / gt_target_points)-th one


@dataclass
class SubsetConfig:
    """Easy/hard split (sec. V-B). rule: 'auto' (light when the dataset varies the Sun, else view),
    'view', 'light', 'light3' (same Sun / easy / hard light) or 'listed' (dataset.json extra.subsets,
    e.g. HPatches i_/v_)."""

    rule: str = "auto"
    view_easy_deg: float = 15.0
    light_alpha_easy_deg: float = LIGHT_EASY_ALPHA_DEG
    light_beta_easy_deg: float = LIGHT_EASY_BETA_DEG


@dataclass
class EvalConfig:
    split: Optional[str] = "test"  # None = every pair
    max_pairs: Optional[int] = None  # evenly spaced subset of the split
    overwrite: bool = False  # replace cached features made with another configuration
    plots: bool = True
    report: bool = True
    progress: bool = True
    detect: DetectConfig = field(default_factory=DetectConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    subsets: SubsetConfig = field(default_factory=SubsetConfig)
