"""LAFE's stride-4 decoder (``model.config.fine``) with its descriptors computed at the keypoints only.

The decoder's descriptor map (:class:`~astrofeat.models.lafe.FineDecoder`) is

    des = normalise( up2(des_8) + W h + b ),   des_8 (D, H/8, W/8), h (E, H/4, W/4), des (D, H/4, W/4)

(``up2``: bilinear, half-pixel centres, edges clamped; ``W (D, E)``, ``b (D,)`` a 1x1 conv). Written densely
it is the largest tensor of the graph (D = 128 channels at stride 4: twice the detection map's bytes) and
the 1x1 conv over every stride-4 pixel cost the extractor more than the whole stride-8 network (session
22: 48.8 against 22.6 ms per 512² image on one core). Bilinear sampling at N keypoints reads at most 4N
of its pixels, and each of those is a blend of 4 stride-8 pixels of ``des_8`` plus one column of ``W h``;
so :func:`split_fine_decoder` cuts the graph before the residual (its **detection graph** returns ``det``
with the decoder's place offsets, ``des_8`` and ``h``, exact sub-graphs of the same nodes, the two maps
channels-last) and :func:`~astrofeat.extract.fine.fine_descriptors` computes the residual, the normalisation and
the bilinear blend at the keypoints in numpy. The result equals the dense graph's sampled descriptors to float32 rounding.

A graph whose ``des`` is not ``normalise(Resize(x) + Conv1x1(y))`` returns None and runs whole. Nothing
here imports torch.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from astrofeat.extract.onnx_head import _attrs, _constant_ones, _detection_graph, _GraphIndex, _normalisation_eps


@dataclass
class FineGraphs:
    """The detection graph (serialised ONNX) and the decoder's descriptor residual as arrays."""

    detection: bytes  # image -> det, [qlt,] des_8 (B, H/8, W/8, D), h (B, H/4, W/4, E): channels-last
    coarse: str  # name of ``des_8`` (the Resize's input) in the detection graph
    hidden: str  # name of ``h`` (the residual conv's input)
    weight: np.ndarray  # (D, E) float32
    bias: np.ndarray  # (D,) float32
    eps: float  # of the normalisation x / max(||x||, eps)
    qlt_ones: bool = False


def split_fine_decoder(model) -> FineGraphs | None:
    """The detection graph and residual weights of an ``onnx.ModelProto`` with LAFE's stride-4 decoder, or None.

    The stride-8 descriptor head stays in the detection graph, dense: run on the cells the keypoints' stride-4
    pixels read (onnx_head's cell graph, raw rows) it measured 14.3 against 13.1 ms per 512² Moon tile and the
    same on asteroid frames (session 23), as the 3x3 filter and the decoder's 2x2 reads reach most cells."""
    index = _GraphIndex(model)
    producer, array = index.producer, index.array
    div = producer.get("des")
    if div is None or div.op_type != "Div":
        return None
    eps = _normalisation_eps(producer, div, array)
    add = producer.get(div.input[0])
    if eps is None or add is None or add.op_type != "Add":
        return None
    nodes = [producer.get(i) for i in add.input]
    if any(n is None for n in nodes):
        return None
    resize = next((n for n in nodes if n.op_type == "Resize"), None)
    conv = next((n for n in nodes if n.op_type == "Conv"), None)
    if resize is None or conv is None:
        return None
    ra = _attrs(resize)
    mode = ra.get("mode", b"nearest")
    ctm = ra.get("coordinate_transformation_mode", b"half_pixel")
    mode, ctm = (v.decode() if isinstance(v, bytes) else v for v in (mode, ctm))
    if mode != "linear" or ctm not in ("half_pixel", "pytorch_half_pixel") or ra.get("antialias", 0):
        return None
    ca = _attrs(conv)
    w = array(conv.input[1])
    b = array(conv.input[2]) if len(conv.input) > 2 and conv.input[2] else None
    if w is None or w.ndim != 4 or w.shape[2:] != (1, 1) or ca.get("group", 1) != 1 \
            or any(ca.get("pads", [0] * 4)) or ca.get("strides", [1, 1]) != [1, 1]:
        return None
    coarse, hidden = resize.input[0], conv.input[0]
    if producer.get(coarse) is None or producer.get(hidden) is None:
        return None
    ones = _constant_ones(producer, "qlt", array)
    bias = np.zeros(w.shape[0], np.float32) if b is None else b.astype(np.float32)
    return FineGraphs(detection=_detection_graph(model, [coarse, hidden], with_qlt=not ones, channels_last=True),
                      coarse=coarse, hidden=hidden, weight=np.ascontiguousarray(w[:, :, 0, 0], np.float32),
                      bias=bias, eps=float(eps), qlt_ones=ones)
