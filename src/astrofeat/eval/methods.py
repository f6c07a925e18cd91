"""Turn a ``--method`` argument into an :class:`~astrofeat.features.Extractor`.

A method is a baseline name (rootsift, sift, orb, akaze), a pretrained peer (``disk-orig``, ``xfeat``;
:mod:`astrofeat.models.peers`), a shipped model name (``astrofeat.load``),
a checkpoint path, or an ``.onnx`` file (the deployment stage's ``astrofeat.deploy.onnx_runtime.OnnxExtractor``,
constructed as ``OnnxExtractor(path, config=DetectConfig)``), or an Extractor object (tests, scripts).
"""
from __future__ import annotations

import re
from pathlib import Path

from astrofeat.eval.config import DetectConfig
from astrofeat.features import Extractor


def slug(name: str) -> str:
    """A file-name-safe version of a method name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "method"


MATCHER_SUFFIXES = ("+lightglue", "+nn")


class WithMatcher:
    """An extractor whose features are matched by ``match_method`` (``"lightglue"`` or ``"nn"``) instead of
    the evaluation's ``match.method``. Its features are the wrapped extractor's (one feature file,
    ``feature_key``); only the table name and the matcher differ."""

    def __init__(self, base, match_method: str):
        self.base = base
        self.match_method = match_method
        self.name = f"{base.name}+{match_method}"
        self.feature_key = getattr(base, "feature_key", base.name)

    def extract(self, image):
        return self.base.extract(image)

    def config(self) -> dict:
        return self.base.config()

    def __getattr__(self, item):
        if item == "base":  # not yet set (unpickling)
            raise AttributeError(item)
        return getattr(self.base, item)


def split_matcher(text: str) -> tuple[str, str | None]:
    """``"disk-orig+lightglue"`` -> ``("disk-orig", "lightglue")``; no suffix -> ``(text, None)``."""
    for suffix in MATCHER_SUFFIXES:
        if text.lower().endswith(suffix) and len(text) > len(suffix):
            return text[: -len(suffix)], suffix[1:]
    return text, None


def resolve_method(spec, detect: DetectConfig | None = None):
    """An Extractor for ``spec`` with the protocol's detection settings ``detect``.

    ``spec`` may end in ``+lightglue`` (or ``+nn``) to pick that matcher for this method alone
    (:class:`WithMatcher`).
    """
    detect = detect or DetectConfig()
    if not isinstance(spec, (str, Path)):
        if not isinstance(spec, Extractor):
            raise ValueError(f"method {spec!r} is neither a name, a path nor an Extractor")
        return spec
    text, matcher = split_matcher(str(spec))
    if matcher is not None:
        return WithMatcher(resolve_method(text, detect), matcher)
    if text.lower() == "xfeat":
        from astrofeat.baselines.xfeat import XFeatConfig, XFeatExtractor

        return XFeatExtractor(XFeatConfig(density=detect.density, max_features=detect.max_features))
    from astrofeat.baselines.opencv import BASELINES, BaselineConfig, make_baseline

    if text.lower() in BASELINES:
        return make_baseline(text, BaselineConfig(density=detect.density, max_features=detect.max_features,
                                                  levels_per_octave=detect.levels_per_octave,
                                                  min_size=detect.min_size))
    if text.lower().endswith(".onnx"):
        if not Path(text).is_file():
            raise ValueError(f"method {text}: ONNX file not found")
        try:
            from astrofeat.deploy.onnx_runtime import OnnxExtractor
        except ImportError as e:
            raise ValueError(f"method {text}: ONNX extraction needs astrofeat.deploy.onnx_runtime ({e})") from None
        return OnnxExtractor(text, config=detect)
    from astrofeat import load
    from astrofeat.eval.detect import DenseExtractor

    try:
        model = load(text)
    except (ImportError, OSError, ValueError) as e:
        raise ValueError(f"method {text!r} is not a baseline ({', '.join(BASELINES)}) and loads as no model: "
                         f"{e}") from None
    name = Path(text).stem if Path(text).exists() else text
    return DenseExtractor(model, detect, name=name)
