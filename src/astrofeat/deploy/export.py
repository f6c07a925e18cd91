"""``astrofeat export``: a network to an ONNX file, fp32 or int8, with its facts as metadata.

The graph itself comes from :func:`astrofeat.deploy.onnx_export.export_onnx` (outputs ``des``,
``det``, ``qlt``; dynamic batch, H, W). This module adds the ``astrofeat.*`` metadata an
:class:`~astrofeat.extract.onnx_runtime.OnnxExtractor` reads (architecture, descriptor stride, input
size multiple, descriptor dimension, precision, where the weights came from), rewrites Softplus into
ops ONNX Runtime vectorises (:func:`rewrite_softplus`) and, with ``int8``, quantises the graph
(:mod:`astrofeat.deploy.quantize`).
"""
from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from astrofeat._version import __version__
from astrofeat.extract.onnx_graph import META_PREFIX, REWRITE_PREFIX


@dataclass
class ExportResult:
    path: Path
    architecture: str
    precision: str
    exporter: str  # the torch exporter that produced the graph
    metadata: dict
    quantization: dict = field(default_factory=dict)
    fidelity: dict = field(default_factory=dict)


def model_metadata(model, source: str) -> dict[str, str]:
    """The ``astrofeat.*`` facts of a :class:`~astrofeat.models.base.DenseFeatureNet` (string values)."""
    meta = getattr(model, "checkpoint_meta", None) or {}
    return {"architecture": getattr(model, "arch_name", "") or type(model).__name__,
            "stride": str(int(model.stride)), "size_multiple": str(int(model.size_multiple)),
            "descriptor_dim": str(int(model.descriptor_dim)), "precision": "fp32", "source": source,
            "weights_sha256": str(meta.get("weights_sha256", "")),
            "config": json.dumps(_config_dict(model), sort_keys=True), "astrofeat_version": __version__}


def _config_dict(model) -> dict:
    from dataclasses import asdict, is_dataclass

    cfg = getattr(model, "config", None)
    return asdict(cfg) if is_dataclass(cfg) else {}


def write_metadata(path: str | Path, metadata: dict[str, str]) -> None:
    """Set ``astrofeat.<key>`` metadata properties of the ONNX file ``path`` (in place, atomically)."""
    import onnx

    path = Path(path)
    proto = onnx.load(str(path))
    keep = [p for p in proto.metadata_props if not p.key.startswith(META_PREFIX)]
    del proto.metadata_props[:]
    proto.metadata_props.extend(keep)
    for k, v in metadata.items():
        proto.metadata_props.add(key=META_PREFIX + k, value=str(v))
    tmp = path.with_name(f".{path.name}.tmp")
    onnx.save(proto, str(tmp))
    tmp.replace(path)


def rewrite_softplus(path: str | Path) -> int:
    """Replace every ``Softplus(x)`` node of the ONNX file ``path`` by ``Relu(x) + Log(1 + Exp(-|x|))``.

    The same function (eq. 1's softplus, overflow-safe; equal to float32 rounding), but ONNX Runtime's
    Softplus kernel is scalar code: on a 512^2 detection map it took ~9 % of LAFE's forward, the
    vectorised Abs/Exp/Log/Relu chain ~1 %. torch's ``softplus(x)`` exports as ``Where(x > 20, x,
    Softplus(x))``; that guard is dropped (:func:`_drop_softplus_guards`): for x > 17 the chain is x
    exactly in float32 (1 + e^-x rounds to 1), so the guard costs two passes over the map (~3 % of
    LAFE's forward at 512^2) and changes nothing. Rewritten in place; returns the number of Softplus
    nodes replaced.
    """
    import onnx
    from onnx import TensorProto, helper

    path = Path(path)
    proto = onnx.load(str(path))
    graph = proto.graph
    if not any(n.op_type == "Softplus" and n.domain in ("", "ai.onnx") for n in graph.node):
        return 0
    one = f"{REWRITE_PREFIX}_one"
    graph.initializer.append(helper.make_tensor(one, TensorProto.FLOAT, [], [1.0]))
    nodes, count = [], 0
    for n in graph.node:
        if n.op_type != "Softplus" or n.domain not in ("", "ai.onnx"):
            nodes.append(n)
            continue
        x, y, p = n.input[0], n.output[0], f"{REWRITE_PREFIX}_{count}"
        nodes += [helper.make_node("Abs", [x], [f"{p}_abs"], name=f"{p}_abs"),
                  helper.make_node("Neg", [f"{p}_abs"], [f"{p}_neg"], name=f"{p}_neg"),
                  helper.make_node("Exp", [f"{p}_neg"], [f"{p}_exp"], name=f"{p}_exp"),
                  helper.make_node("Add", [f"{p}_exp", one], [f"{p}_1p"], name=f"{p}_1p"),
                  helper.make_node("Log", [f"{p}_1p"], [f"{p}_log"], name=f"{p}_log"),
                  helper.make_node("Relu", [x], [f"{p}_relu"], name=f"{p}_relu"),
                  helper.make_node("Add", [f"{p}_relu", f"{p}_log"], [y], name=f"{p}_sum")]
        count += 1
    del graph.node[:]
    graph.node.extend(_drop_softplus_guards(graph, nodes))
    onnx.checker.check_model(proto)
    tmp = path.with_name(f".{path.name}.tmp")
    onnx.save(proto, str(tmp))
    tmp.replace(path)
    return count


def _drop_softplus_guards(graph, nodes: list) -> list:
    """``nodes`` without ``Where(Greater(x, t), x, s)`` where ``s`` is a rewritten softplus of ``x`` and
    the constant ``t >= 17`` (the chain equals x there); the Where's readers read ``s``, a graph output
    named by the Where keeps its name (the chain's last node is renamed to it)."""
    from onnx import numpy_helper

    inits = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    producer = {o: n for n in nodes for o in n.output}
    outputs = {o.name for o in graph.output}
    rename, drop, guards = {}, set(), set()
    for n in nodes:
        if n.op_type != "Where" or len(n.input) != 3:
            continue
        cond, x, s = n.input
        g, chain = producer.get(cond), producer.get(s)
        t = inits.get(g.input[1]) if g is not None and g.op_type == "Greater" and len(g.input) == 2 else None
        if t is None or t.size != 1 or float(t) < 17.0 or g.input[0] != x or chain is None \
                or not chain.name.startswith(REWRITE_PREFIX) or chain.op_type != "Add" \
                or producer[chain.input[0]].input[0] != x:
            continue
        readers = [m for m in nodes if cond in m.input and m is not n]
        drop.add(id(n))
        if not readers:
            drop.add(id(g))
            guards.add(g.input[1])
        if n.output[0] in outputs:
            chain.output[0] = n.output[0]
            rename[s] = n.output[0]
        else:
            rename[n.output[0]] = s
    kept = [n for n in nodes if id(n) not in drop]
    for n in kept:
        for i, name in enumerate(n.input):
            if name in rename:
                n.input[i] = rename[name]
    read = {i for n in kept for i in n.input}
    orphans = [i for i in graph.initializer if i.name not in read and i.name in guards]
    for i in orphans:  # the guards' thresholds (ONNX Runtime warns about unused initialisers)
        graph.initializer.remove(i)
    return kept


def load_network(spec, random_init: bool = False):
    """(model, source) for a shipped name, a checkpoint path or an ``nn.Module``; ``random_init``
    builds the named architecture with fresh random weights (timings only: its features mean nothing)."""
    from astrofeat.extract.detect import DenseExtractor
    from astrofeat.extract.methods import make_extractor
    from astrofeat.models.registry import build

    if not isinstance(spec, (str, Path)):
        return spec.eval(), f"in-memory {type(spec).__name__}"
    if random_init:
        return build(str(spec)).eval(), f"{spec} (random initialisation, untrained)"
    ex = make_extractor(spec)
    if type(ex) is not DenseExtractor:  # a baseline, a peer with its own detection, an ONNX file
        raise ValueError(f"{spec} is a {type(ex).__name__}, not a network of this project's dense contract: "
                         f"only networks export to ONNX")
    return ex.model, str(spec)


def export_model(spec, out: str | Path, int8: bool = False, calibration: str | Path | None = None,
                 calibration_images: int = 32, calibration_size: int | None = 512, calibration_method: str = "minmax",
                 per_channel: bool = True, random_init: bool = False, opset: int = 18, seed: int = 0,
                 exporter: str = "dynamo") -> ExportResult:
    """Export network ``spec`` to ``out`` (.onnx): fp32, or with ``int8`` statically quantised on
    ``calibration_images`` images drawn from ``calibration`` (a pair dataset, folder, list or glob).

    ``spec`` may also be an fp32 ``.onnx`` file written by this function: with ``int8`` it is only
    quantised (:func:`quantize_onnx`). ``exporter``: ``"dynamo"`` (torch.export, the default) or
    ``"torchscript"`` (much faster to run, same outputs). For int8 the result also holds the
    int8-vs-fp32 fidelity on calibration images (:func:`astrofeat.deploy.quantize.compare_precisions`).
    """
    from astrofeat.deploy.onnx_export import export_onnx

    out = Path(out)
    if out.suffix.lower() != ".onnx":
        raise ValueError(f"--out {out}: the file name must end in .onnx")
    if int8 and calibration is None:
        raise ValueError("--int8 needs --calibration DATASET (a pair dataset, image folder, list or glob)")
    quant = dict(calibration=calibration, calibration_images=calibration_images, calibration_size=calibration_size,
                 calibration_method=calibration_method, per_channel=per_channel, seed=seed)
    if isinstance(spec, (str, Path)) and str(spec).lower().endswith(".onnx"):
        if not int8:
            raise ValueError(f"{spec}: already an ONNX file; pass --int8 to quantise it")
        return quantize_onnx(spec, out, **quant)
    model, source = load_network(spec, random_init)
    meta = model_metadata(model, source)
    work = Path(tempfile.mkdtemp(prefix="astrofeat_export_"))
    try:
        fp32 = work / "fp32.onnx"
        used = export_onnx(model, fp32, opset=opset, exporter=exporter)
        meta.update(exporter=used, softplus_rewritten=str(rewrite_softplus(fp32)))
        write_metadata(fp32, meta)
        if int8:
            return quantize_onnx(fp32, out, **quant)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(fp32), out)
        return ExportResult(out, meta["architecture"], "fp32", used, meta)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def quantize_onnx(fp32_path: str | Path, out: str | Path, calibration: str | Path, calibration_images: int = 32,
                  calibration_size: int | None = 512, calibration_method: str = "minmax", per_channel: bool = True,
                  seed: int = 0) -> ExportResult:
    """An int8 copy of the fp32 ONNX file ``fp32_path`` at ``out``, calibrated on ``calibration_images``
    images drawn from ``calibration``; its metadata is the fp32 file's with precision int8 and the
    calibration recorded."""
    import onnx

    from astrofeat.deploy.inputs import image_source
    from astrofeat.deploy.quantize import compare_precisions, pick, quantize_int8

    fp32_path, out = Path(fp32_path), Path(out)
    if fp32_path.resolve() == out.resolve():
        raise ValueError(f"--out {out}: must differ from the fp32 file")
    images = pick(image_source(calibration), calibration_images, seed)
    props = onnx.load(str(fp32_path), load_external_data=False).metadata_props
    meta = {p.key[len(META_PREFIX):]: p.value for p in props if p.key.startswith(META_PREFIX)}
    if meta.get("precision", "fp32") != "fp32":
        raise ValueError(f"{fp32_path}: precision is {meta['precision']}, quantise an fp32 file")
    work = Path(tempfile.mkdtemp(prefix="astrofeat_quant_out_"))
    try:
        q8 = work / "int8.onnx"
        summary = quantize_int8(fp32_path, q8, images, calibration_size, per_channel, calibration_method)
        meta = {**meta, "precision": "int8", "calibration": json.dumps(
            {"source": str(calibration), "images": summary["calibration_images"], "size": calibration_size,
             "method": calibration_method, "per_channel": per_channel})}
        write_metadata(q8, meta)
        fidelity = compare_precisions(fp32_path, q8, images[:8], calibration_size)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(q8), out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return ExportResult(out, meta.get("architecture", ""), "int8", meta.get("exporter", ""), meta, summary, fidelity)
