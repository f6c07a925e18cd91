"""Turn a ``--method`` argument into an :class:`~astrofeat.features.Extractor`.

A method is a baseline name (rootsift, sift, orb, akaze), a shipped model name (``astrofeat.load``),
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


def resolve_method(spec, detect: DetectConfig | None = None):
    """An Extractor for ``spec`` with the protocol's detection settings ``detect``."""
    detect = detect or DetectConfig()
    if not isinstance(spec, (str, Path)):
        if not isinstance(spec, Extractor):
            raise ValueError(f"method {spec!r} is neither a name, a path nor an Extractor")
        return spec
    text = str(spec)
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
