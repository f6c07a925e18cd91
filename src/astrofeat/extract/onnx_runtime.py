"""Sparse features from an exported network with ONNX Runtime (sec. V-C: LAFE on board).

:class:`OnnxExtractor` is the torch :class:`~astrofeat.extract.detect.DenseExtractor` with the network
replaced by an ONNX Runtime session: only :meth:`OnnxExtractor.dense_maps` differs, so pyramid,
resizing, NMS, top-N and descriptor sampling are the same code on both paths. Nothing here imports
torch, so an extraction process holds only ONNX Runtime, numpy, scipy and OpenCV in memory.

An ONNX file written by ``astrofeat export`` carries its network's facts as metadata
(:data:`~astrofeat.extract.onnx_graph.META_PREFIX` keys: architecture, stride, size_multiple, descriptor_dim, precision, source).
A file without them (exported by other means) still works: the descriptor stride is measured by
running the graph once on a 64 x 64 image, and H, W are rounded to multiples of 8 (DESIGN.md).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from astrofeat.extract.config import DetectConfig
from astrofeat.extract.detect import DenseExtractor
from astrofeat.extract.onnx_graph import DEFAULT_SIZE_MULTIPLE, META_PREFIX, OUTPUT_NAMES
from astrofeat.io import file_sha256


def all_threads() -> int:
    """CPU cores this process may run on (its affinity mask, else ``os.cpu_count()``)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def session_options(threads: int | None = None):
    """ONNX Runtime CPU session options for ``threads`` intra-op threads (None or 0: all cores).

    One inter-op thread and sequential execution: the graphs are chains, and a second pool would only
    compete with the first for the same cores. With one thread ORT creates no pool at all; with more,
    its workers do not spin between operators (spinning keeps a core busy that the sparse stage,
    OpenCV or another process on a small shared machine needs; measured in benchmarks/results/).
    Denormals are flushed to zero (no effect on the maps at float32 tolerance).
    """
    import onnxruntime as ort

    n = int(threads or 0) or all_threads()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = n
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3  # warnings about unused initialisers etc. are noise for users
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    if n > 1:
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return opts


def make_session(path: str | Path | bytes, threads: int | None = None, name: str | None = None):
    """An ONNX Runtime CPU session for a file (or a serialised model) with :func:`session_options`."""
    import onnxruntime as ort

    source = path if isinstance(path, bytes) else str(path)
    try:
        return ort.InferenceSession(source, session_options(threads), providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - ORT raises its own exception types for bad files
        raise ValueError(f"{name or path}: ONNX Runtime cannot load this file ({type(e).__name__}: {e})") from None


def read_onnx_metadata(session) -> dict[str, str]:
    """The ``astrofeat.*`` metadata of a session's model, prefix removed (empty if none)."""
    props = session.get_modelmeta().custom_metadata_map or {}
    return {k[len(META_PREFIX):]: v for k, v in props.items() if k.startswith(META_PREFIX)}


class OnnxExtractor(DenseExtractor):
    """:class:`~astrofeat.features.Extractor` running an exported network with ONNX Runtime.

    path:    an ONNX file whose graph takes ``image (B, 1, H, W)`` float32 in [0, 1] and returns
             ``des (B, D, H/s, W/s)``, ``det (B, 1, H, W)``, ``qlt (B, 1, H, W)`` (``astrofeat export``).
    config:  detection settings (NMS, budget, pyramid), the same as for the torch path.
    threads: ONNX Runtime ``intra_op_num_threads``; None or 0 = all cores. Does not change the output.
    name:    table name; default the file's stem.
    sparse_head: run LAFE's descriptor head only at the cells the keypoints need
             (:mod:`astrofeat.extract.onnx_head`), or the stride-4 decoder's descriptor residual only at
             the keypoints' pixels (:mod:`astrofeat.extract.onnx_fine`); same keypoints, descriptors
             equal to float32 rounding; graphs with neither, and ``False``, run the whole graph.
    """

    def __init__(self, path: str | Path, config: DetectConfig | None = None, threads: int | None = None,
                 name: str | None = None, sparse_head: bool = True):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: ONNX file not found")
        self.path = path
        self.threads = threads
        self.session = make_session(path, threads)
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise ValueError(f"{path}: expected one input (B, 1, H, W), got "
                             f"{[(i.name, i.shape) for i in inputs]}")
        self.input_name = inputs[0].name
        outputs = [o.name for o in self.session.get_outputs()]
        missing = [k for k in OUTPUT_NAMES if k not in outputs]
        if missing:
            raise ValueError(f"{path}: graph outputs {outputs} lack {missing} (expected des, det, qlt)")
        self.metadata = read_onnx_metadata(self.session)
        size_multiple = int(self.metadata.get("size_multiple", DEFAULT_SIZE_MULTIPLE))
        stride = int(self.metadata["stride"]) if "stride" in self.metadata else self._measure_stride()
        super().__init__(model=None, config=config, name=name or path.stem, stride=stride,
                         size_multiple=size_multiple, fingerprint=file_sha256(path))
        self.precision = self.metadata.get("precision") or ("int8" if self._has_quantize_nodes() else "fp32")
        self.head = None  # LAFE's stride-8 descriptor head on cells (onnx_head.HeadGraphs)
        self.fine = None  # or the stride-4 decoder's residual at the keypoints (onnx_fine.FineGraphs)
        self.cell_run_seconds = [0.0, 0.0]  # wall, CPU spent in the cell graph (bench books it to inference)
        if sparse_head and self.stride > 1:
            self._load_head()

    @property
    def sparse(self) -> bool:
        """Whether descriptors are computed at the keypoints (:meth:`detection_maps` + :meth:`describe`)
        instead of sampled from a whole dense map."""
        return self.head is not None or self.fine is not None

    def _load_head(self) -> None:
        import onnx

        from astrofeat.extract.onnx_fine import split_fine_decoder
        from astrofeat.extract.onnx_head import split_descriptor_head

        model = onnx.load(str(self.path))
        graphs = split_descriptor_head(model)
        if graphs is not None:
            self.head = graphs
            self.cell_session = make_session(graphs.cells, self.threads, f"{self.path} (descriptor cells)")
        else:
            graphs = split_fine_decoder(model)
            if graphs is None:
                return
            self.fine = graphs
        self.detection_session = make_session(graphs.detection, self.threads, f"{self.path} (detection graph)")

    def _measure_stride(self) -> int:
        side = 64
        maps = self._run(np.zeros((side, side), np.float32))
        hs = maps["des"].shape[-2]
        if hs < 1 or side % hs:
            raise ValueError(f"{self.path}: des height {hs} for a {side}x{side} input is not {side}/stride")
        return side // hs

    def _has_quantize_nodes(self) -> bool:
        import onnx

        graph = onnx.load(str(self.path), load_external_data=False).graph
        return any(n.op_type in ("QuantizeLinear", "QLinearConv", "ConvInteger") for n in graph.node)

    def config(self) -> dict:
        cfg = super().config()
        cfg.update(model="onnx", onnx_sha256=cfg.pop("weights_sha256"), precision=self.precision,
                   architecture=self.metadata.get("architecture", ""))
        return cfg

    def _run(self, image: np.ndarray) -> dict[str, np.ndarray]:
        x = np.ascontiguousarray(image, np.float32)[None, None]
        out = self.session.run(list(OUTPUT_NAMES), {self.input_name: x})
        return dict(zip(OUTPUT_NAMES, out))

    def dense_maps(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Network maps of one (H, W) float32 image (sides multiples of ``size_multiple``):
        ``des (D, H/s, W/s)``, ``det (H, W)``, ``qlt (H, W)``."""
        out = self._run(image)
        return {"des": out["des"][0], "det": out["det"][0, 0], "qlt": out["qlt"][0, 0]}

    def detection_maps(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """``det (H, W)``, ``qlt (H, W)`` and what :meth:`describe` reads of one image (needs :attr:`sparse`):
        the descriptor head's input ``feat (C, H/8, W/8)``, or the decoder's ``coarse (H/8, W/8, D)`` and
        ``hidden (H/4, W/4, E)`` (channels-last)."""
        graphs = self.head or self.fine
        x = np.ascontiguousarray(image, np.float32)[None, None]
        out = self.detection_session.run(None, {self.input_name: x})
        det = out.pop(0)
        qlt = (np.broadcast_to(np.float32(1.0), det.shape[-2:]) if graphs.qlt_ones  # LAFE: a read-only view
               else out.pop(0)[0, 0])
        maps = {"det": det[0, 0], "qlt": qlt}
        if self.head is not None:
            maps["feat"] = out[0][0]
        else:
            maps["coarse"], maps["hidden"] = out[0][0], out[1][0]
        return maps

    def describe(self, maps: dict[str, np.ndarray], xy: np.ndarray) -> np.ndarray:
        """Descriptors ``(n, D)`` at level pixels ``xy (n, 2)`` from :meth:`detection_maps`' ``maps``.

        Cell graph: the head on the cells bilinear sampling reads, blended there as :func:`sample_descriptors`
        blends the dense map (the cell graph does both, in float32). Decoder: :func:`fine_descriptors`."""
        if self.fine is not None:
            from astrofeat.extract.fine import fine_descriptors

            g = self.fine
            return fine_descriptors(maps["coarse"], maps["hidden"], g.weight, g.bias, g.eps, xy)
        from astrofeat.extract.onnx_head import head_cells

        feat = maps["feat"]
        c, hs, ws = feat.shape
        if len(xy) == 0:
            return np.zeros((0, self.cell_session.get_outputs()[0].shape[-1]), np.float32)
        cells, inputs, taps, corners, fu, fv, btaps = head_cells(xy, self.stride, hs, ws, self.head.kernel,
                                                                 self.head.blur)
        rows = feat.reshape(c, hs * ws).take(inputs, axis=1).T  # (U, C); ORT copies a transposed view itself
        fu, fv = fu.astype(np.float32), fv.astype(np.float32)
        weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])[:, :, None]  # (4, n, 1)
        t, c0 = time.perf_counter(), time.process_time()
        feeds = {"feat_cells": rows, "taps": taps, "corners": corners, "weights": weights}
        if btaps is not None:
            feeds["btaps"] = btaps
        desc = self.cell_session.run(None, feeds)[0]  # (n, D)
        self.cell_run_seconds[0] += time.perf_counter() - t
        self.cell_run_seconds[1] += time.process_time() - c0
        return desc

    def __repr__(self) -> str:
        return f"OnnxExtractor({str(self.path)!r}, threads={self.threads}, precision={self.precision!r})"
