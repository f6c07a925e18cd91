"""LAFE's descriptor head evaluated only at the cells the keypoints need (sec. III-B-1, Fig. 3).

The dense graph computes the descriptor head (a GIRB: 1x1 expand, activation, kxk depthwise,
activation, 1x1 project; then a 1x1 conv to D and L2 normalisation) on every stride-8 cell, about half
of LAFE's forward pass, while bilinear sampling at N = round(0.001 h w) keypoints reads at most 4N cells
(sec. III-D; at 512^2 typically ~700 of 4096). :func:`split_descriptor_head` finds that head in an
exported graph by its pattern and returns

- the **detection graph**: the same graph up to ``det``, ``qlt`` and the head's input feature map
  (an exact sub-graph, so ``det`` and ``qlt`` are computed by the same nodes; a ``qlt`` that is a constant
  map of ones, LAFE's, is left out and the extractor returns a broadcast view of ones for it);
- the **cell graph**: the head's operations on a list of cells, as matrix products: expand on the cells
  the depthwise kernels reach, the depthwise filter as one gather and multiply per tap (zero outside the
  map, as the dense graph's zero padding), project and the final conv (one product: both are linear), the
  same normalisation ``x / max(||x||, eps)``; then the bilinear blend of each keypoint's four cells and its
  normalisation (:func:`~astrofeat.extract.detect.sample_descriptors`' arithmetic in float32).

A fixed 3x3 depthwise filter between the final conv and the normalisation, on the map padded by edge
replication (LAFE's ``desc_blur``), is found too: the head then runs on the cells' clamped 3x3 neighbourhoods
and the cell graph filters before it normalises.

The descriptors equal the dense map's at those cells to float32 rounding (different summation
order). A graph whose head does not match the pattern (squeeze-excitation in the head, a residual,
another architecture) returns None and is run densely. Nothing here imports torch.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from astrofeat.extract.onnx_graph import INPUT_NAME

ACTIVATIONS = ("HardSwish", "Relu", "Clip", "LeakyRelu", "HardSigmoid", "Sigmoid")


@dataclass
class HeadGraphs:
    """The two graphs (serialised ONNX models) and the facts the extractor needs."""

    detection: bytes  # image -> det, qlt, feat (det, feat when qlt_ones)
    cells: bytes  # feat_cells (U, C), taps (k*k, K), corners (4, n), weights (4, n, 1) -> desc (n, D)
    feature: str  # name of the head's input in the detection graph
    kernel: int  # depthwise kernel side k (odd)
    qlt_ones: bool = False  # the graph's qlt is a constant 1 (LAFE has no reliability map): not computed
    blur: bool = False  # a 3x3 filter of the raw map before normalisation: the cell graph takes btaps (9, K)


def _attrs(node) -> dict:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


class _GraphIndex:
    """Producers and constant values of a graph's tensors, for pattern matching."""

    def __init__(self, model) -> None:
        g = model.graph
        self.producer = {o: n for n in g.node for o in n.output}
        self.inits = {i.name: i for i in g.initializer}
        self.consts = {n.output[0]: n for n in g.node if n.op_type == "Constant"}

    def array(self, name: str):
        """The value of a constant tensor (an initializer, a Constant, or an Identity of one: the TorchScript
        exporter shares equal initializers that way), else None."""
        from onnx import numpy_helper

        for _ in range(8):
            if name in self.inits:
                return numpy_helper.to_array(self.inits[name])
            if name in self.consts:
                return numpy_helper.to_array(_attrs(self.consts[name])["value"])
            n = self.producer.get(name)
            if n is None or n.op_type != "Identity":
                return None
            name = n.input[0]
        return None

    def conv(self, name: str, depthwise: bool):
        """``(node, weight, bias)`` if ``name`` is a stride-1 Conv with constant weights and bias: a 1x1 conv, or
        with ``depthwise`` an odd kxk depthwise conv with 'same' zero padding; else None."""
        n = self.producer.get(name)
        if n is None or n.op_type != "Conv" or len(n.input) < 3:
            return None
        w, b, a = self.array(n.input[1]), self.array(n.input[2]), _attrs(n)
        if w is None or b is None or a.get("strides", [1, 1]) != [1, 1] or a.get("dilations", [1, 1]) != [1, 1]:
            return None
        k = w.shape[-1]
        if depthwise:
            if a.get("group") != w.shape[0] or w.shape[1] != 1 or w.shape[2] != k or k % 2 == 0 \
                    or a.get("pads", [0] * 4) != [k // 2] * 4:
                return None
        elif a.get("group", 1) != 1 or w.shape[2:] != (1, 1) or any(a.get("pads", [0] * 4)):
            return None
        return n, w.astype(np.float32), b.astype(np.float32)

    def activation(self, name: str):
        n = self.producer.get(name)
        if n is None or n.op_type not in ACTIVATIONS:
            return None
        extra = [self.array(i) for i in n.input[1:] if i]
        return None if any(e is None for e in extra) else (n, extra)


def match_head(index: _GraphIndex, top: str) -> dict | None:
    """LAFE's descriptor head ending at tensor ``top`` (its raw map: the final 1x1 conv, or the fixed 3x3 edge
    filter of it), as its pieces (expand, act1, dw, act2, project, final, blur, feature), or None."""
    blur = _edge_blur(index.producer, top, index.array)
    if blur is not None:  # filter3x3(pad_edge(final conv))
        blur, top = blur
    final = index.conv(top, False)
    project = final and index.conv(final[0].input[0], False)
    act2 = project and index.activation(project[0].input[0])
    dw = act2 and index.conv(act2[0].input[0], True)
    act1 = dw and index.activation(dw[0].input[0])
    expand = act1 and index.conv(act1[0].input[0], False)
    if not expand:
        return None
    feature = expand[0].input[0]
    if index.producer.get(feature) is None:  # the head must sit on a computed map, not the image
        return None
    return dict(expand=expand, act1=act1, dw=dw, act2=act2, project=project, final=final, blur=blur, feature=feature)


def split_descriptor_head(model) -> HeadGraphs | None:
    """The detection graph and the cell graph of an ``onnx.ModelProto`` with LAFE's head, or None."""
    index = _GraphIndex(model)
    div = index.producer.get("des")
    if div is None or div.op_type != "Div":
        return None
    head = match_head(index, div.input[0])
    eps = _normalisation_eps(index.producer, div, index.array)
    if head is None or eps is None:
        return None
    ones = _constant_ones(index.producer, "qlt", index.array)
    cells = _cell_graph(head["expand"], head["act1"], head["dw"], head["act2"], head["project"], head["final"], eps,
                        head["blur"])
    return HeadGraphs(detection=_detection_graph(model, head["feature"], with_qlt=not ones), cells=cells,
                      feature=head["feature"], kernel=int(head["dw"][1].shape[-1]), qlt_ones=ones,
                      blur=head["blur"] is not None)


def _edge_blur(producer, name: str, array):
    """``(weights (D, 9), input)`` if ``name`` is a bias-free 3x3 depthwise Conv of constant weights on an
    edge-replicating Pad of one cell per side, else None."""
    n = producer.get(name)
    if n is None or n.op_type != "Conv" or len(n.input) != 2:
        return None
    w, a = array(n.input[1]), _attrs(n)
    if w is None or w.ndim != 4 or w.shape[1:] != (1, 3, 3) or a.get("group") != w.shape[0] \
            or any(a.get("pads", [0] * 4)) or a.get("strides", [1, 1]) != [1, 1] or a.get("dilations", [1, 1]) != [1, 1]:
        return None
    pad = producer.get(n.input[0])
    if pad is None or pad.op_type != "Pad" or _attrs(pad).get("mode") not in (b"edge", "edge") or len(pad.input) < 2:
        return None
    pads = array(pad.input[1])
    if pads is None:  # the TorchScript exporter computes F.pad's pads from constants: fold them
        pads = _fold_constant(producer, pad.input[1], array)
    if pads is None or list(np.asarray(pads).ravel()) != [0, 0, 1, 1, 0, 0, 1, 1]:
        return None
    return w.reshape(w.shape[0], 9).astype(np.float32), pad.input[0]


def _constant_ones(producer, name: str, array) -> bool:
    """Whether ``name`` is ``Expand(1, shape)`` or ``ConstantOfShape(shape, value=1)`` (``torch.ones_like`` as
    the dynamo / TorchScript exporters write it): a map of ones whatever the image, which the extractor can
    stand in for with a broadcast view instead of 1 MB of output."""
    from onnx import numpy_helper

    node = producer.get(name)
    if node is None:
        return False
    if node.op_type == "Expand":
        value = array(node.input[0])
    elif node.op_type == "ConstantOfShape":
        value = _attrs(node).get("value")
        value = numpy_helper.to_array(value) if value is not None else np.zeros(1, np.float32)  # default: 0
    else:
        return False
    return value is not None and value.size == 1 and float(np.asarray(value).ravel()[0]) == 1.0


def _normalisation_eps(producer, div, array) -> float | None:
    """eps of ``des = q / max(||q||_2 over channels, eps)`` (F.normalize as exported), else None."""
    q = div.input[0]
    node = producer.get(div.input[1])
    eps = None
    for _ in range(4):
        if node is None:
            return None
        if node.op_type == "ReduceL2":
            axes = _attrs(node).get("axes")
            if axes is None and len(node.input) > 1:
                axes = array(node.input[1])
            ok = node.input[0] == q and axes is not None and list(np.atleast_1d(axes)) == [1]
            return float(eps) if ok and eps is not None else None
        if node.op_type == "Clip" and len(node.input) > 1 and node.input[1]:
            eps = array(node.input[1])
            if eps is None or (len(node.input) > 2 and node.input[2]):
                return None
        elif node.op_type != "Expand":
            return None
        node = producer.get(node.input[0])
    return None


def _detection_graph(model, feature: str | list[str], with_qlt: bool = True, channels_last: bool = False) -> bytes:
    """The nodes ``det``, ``qlt`` (unless not ``with_qlt``) and ``feature`` (a name or a list of names) depend
    on, as a model with those outputs; with ``channels_last`` each feature map is returned as ``(B, H, W, C)``
    (a Transpose, output ``NAME_hwc``: ONNX Runtime writes its blocked layout out channels-last at no extra
    cost, and the sparse stage then gathers whole rows)."""
    from onnx import TensorProto, helper

    g = model.graph
    producer = {o: n for n in g.node for o in n.output}
    features = [feature] if isinstance(feature, str) else list(feature)
    outputs = ["det", "qlt", *features] if with_qlt else ["det", *features]
    needed, stack = set(), list(outputs)
    while stack:
        n = producer.get(stack.pop())
        if n is not None and id(n) not in needed:
            needed.add(id(n))
            stack.extend(i for i in n.input if i)
    nodes = [n for n in g.node if id(n) in needed]
    used = {i for n in nodes for i in n.input}
    known = {v.name: v for v in (*g.output, *g.value_info)}
    if channels_last:
        nodes = nodes + [helper.make_node("Transpose", [f], [f"{f}_hwc"], perm=[0, 2, 3, 1]) for f in features]
        outputs = [o if o not in features else f"{o}_hwc" for o in outputs]
    graph = helper.make_graph(nodes, g.name or "astrofeat_detection", list(g.input),
                              [known.get(o) or helper.make_tensor_value_info(o, TensorProto.FLOAT, None)
                               for o in outputs],
                              [i for i in g.initializer if i.name in used],
                              value_info=[v for v in g.value_info if v.name in used])
    sub = helper.make_model(graph, opset_imports=list(model.opset_import), ir_version=model.ir_version)
    sub.functions.extend(model.functions)  # the dynamo exporter may reference local functions
    return sub.SerializeToString()


def _fold_constant(producer, name: str, array, limit: int = 32):
    """The value of ``name`` if the nodes it depends on read only constants (at most ``limit`` nodes), by
    running them with ONNX's reference evaluator; else None."""
    from onnx import helper, numpy_helper
    from onnx.reference import ReferenceEvaluator

    nodes, inits, stack, seen = [], {}, [name], set()
    while stack:
        x = stack.pop()
        if x in seen or not x:
            continue
        seen.add(x)
        value = array(x)
        if value is not None:
            inits[x] = value
            continue
        n = producer.get(x)
        if n is None or len(nodes) >= limit:
            return None  # a graph input, or too far
        nodes.append(n)
        stack.extend(n.input)
    ordered, known = [], set(inits)
    while nodes:  # topological order: a node once all its inputs are known
        ready = [n for n in nodes if all(i in known or not i for i in n.input)]
        if not ready:
            return None
        for n in ready:
            ordered.append(n)
            known.update(n.output)
            nodes.remove(n)
    graph = helper.make_graph(ordered, "fold", [], [helper.make_tensor_value_info(name, 0, None)],
                              [numpy_helper.from_array(np.asarray(v), k) for k, v in inits.items()])
    try:
        return ReferenceEvaluator(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])).run(None, {})[0]
    except Exception:  # noqa: BLE001 - any node the evaluator cannot run means: not a known constant
        return None


def _cell_graph(expand, act1, dw, act2, project, final, eps: float, blur=None) -> bytes:
    """feat_cells (U, C) float32, taps (k*k, K) int64 row indices into the U expanded cells (U = the zero
    row outside the map), corners (4, n) int64 rows of the K cells, weights (4, n, 1) float32 -> desc (n, D):
    the head on the K cells (each L2-normalised, as the dense map), blended at the n points, normalised.
    With ``blur (D, 9)``: the head runs on S cells (taps (k*k, S)) and btaps (9, K) int64, rows of those S
    cells, give each of the K cells its 3x3 neighbourhood (edges clamped), filtered before the normalisation.

    The projection and the final 1x1 conv are two linear maps in a row (no activation between them), so
    they run as one product ``x (W_p W_f) + (b_p W_f + b_f)`` (composed in float64): ~11 % fewer
    multiplications than the dense graph, equal to float32 rounding."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    _, we, be = expand
    _, wd, bd = dw
    _, wp, bp = project
    _, wf, bf = final
    e, c = we.shape[:2]
    k = wd.shape[-1]
    w_pf = wp[:, :, 0, 0].T.astype(np.float64) @ wf[:, :, 0, 0].T.astype(np.float64)
    b_pf = bp.astype(np.float64) @ wf[:, :, 0, 0].T.astype(np.float64) + bf
    inits = [numpy_helper.from_array(np.ascontiguousarray(a, np.float32), n) for a, n in
             ((we[:, :, 0, 0].T, "we"), (be, "be"), (bd, "bd"), (w_pf, "wpf"), (b_pf, "bpf"),
              (np.zeros((1, e)), "zero_row"), (np.array(eps), "eps"), (np.array(1e-12), "eps_blend"))]
    inits += [numpy_helper.from_array(np.array([1], np.int64), "axis1"),
              numpy_helper.from_array(np.array([0], np.int64), "axis0")]
    nodes = [helper.make_node("Gemm", ["feat_cells", "we", "be"], ["e_lin"])]
    nodes += _copy_activation(act1, "e_lin", "e_act", "a1", inits)
    nodes.append(helper.make_node("Concat", ["e_act", "zero_row"], ["e_pad"], axis=0))
    # tap j = (dy, dx) of the depthwise kernel, row-major
    acc = _tap_sum("taps", "e_pad", [wd[:, 0, j // k, j % k] for j in range(k * k)], "", nodes, inits)
    nodes.append(helper.make_node("Add", [acc, "bd"], ["d_lin"]))
    nodes += _copy_activation(act2, "d_lin", "d_act", "a2", inits)
    nodes.append(helper.make_node("Gemm", ["d_act", "wpf", "bpf"], ["q_raw" if blur is not None else "q"]))
    if blur is not None:  # the 3x3 filter of the dense graph, on the clamped neighbours: (S, D) -> (K, D)
        acc = _tap_sum("btaps", "q_raw", [blur[:, j] for j in range(9)], "b", nodes, inits)
        nodes.append(helper.make_node("Identity", [acc], ["q"]))
    btaps = [helper.make_tensor_value_info("btaps", TensorProto.INT64, [9, "keypoint_cells"])] if blur is not None else []
    nodes += [helper.make_node("ReduceL2", ["q", "axis1"], ["q_norm"], keepdims=1),
              helper.make_node("Max", ["q_norm", "eps"], ["q_den"]),
              helper.make_node("Div", ["q", "q_den"], ["cell_desc"]),  # (K, D) as the dense map's cells
              # bilinear sampling (extract.detect.interpolate_corners): the four corners of each point, blended
              helper.make_node("Gather", ["cell_desc", "corners"], ["corner_desc"], axis=0),  # (4, n, D)
              helper.make_node("Mul", ["corner_desc", "weights"], ["weighted"]),
              helper.make_node("ReduceSum", ["weighted", "axis0"], ["blend"], keepdims=0),  # (n, D)
              helper.make_node("ReduceL2", ["blend", "axis1"], ["b_norm"], keepdims=1),
              helper.make_node("Max", ["b_norm", "eps_blend"], ["b_den"]),
              helper.make_node("Div", ["blend", "b_den"], ["desc"])]
    graph = helper.make_graph(
        nodes, "astrofeat_descriptor_cells",
        [helper.make_tensor_value_info("feat_cells", TensorProto.FLOAT, ["cells", c]),
         helper.make_tensor_value_info("taps", TensorProto.INT64, [k * k, "head_cells"]),
         helper.make_tensor_value_info("corners", TensorProto.INT64, [4, "keypoints"]),
         helper.make_tensor_value_info("weights", TensorProto.FLOAT, [4, "keypoints", 1])] + btaps,
        [helper.make_tensor_value_info("desc", TensorProto.FLOAT, ["keypoints", wf.shape[0]])], inits)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    onnx.checker.check_model(proto)
    return proto.SerializeToString()


def _tap_sum(taps: str, rows: str, weights: list, prefix: str, nodes: list, inits: list) -> str:
    """Append to ``nodes`` the sum over taps j of ``rows[taps[j]] * weights[j]`` (a per-channel weight each):
    one Gather of the tap's row indices, one of the rows, one Mul and an Add per tap. Returns the sum's name."""
    from onnx import helper, numpy_helper

    acc = None
    for j, w in enumerate(weights):
        inits += [numpy_helper.from_array(np.array(j, np.int64), f"{prefix}tap{j}"),
                  numpy_helper.from_array(np.ascontiguousarray(w, np.float32), f"{prefix}w{j}")]
        nodes += [helper.make_node("Gather", [taps, f"{prefix}tap{j}"], [f"{prefix}idx{j}"], axis=0),
                  helper.make_node("Gather", [rows, f"{prefix}idx{j}"], [f"{prefix}g{j}"], axis=0),
                  helper.make_node("Mul", [f"{prefix}g{j}", f"{prefix}w{j}"], [f"{prefix}m{j}"])]
        if acc is not None:
            nodes.append(helper.make_node("Add", [acc, f"{prefix}m{j}"], [f"{prefix}s{j}"]))
        acc = f"{prefix}m{j}" if acc is None else f"{prefix}s{j}"
    return acc


def _copy_activation(act, x: str, y: str, prefix: str, inits: list) -> list:
    from onnx import helper, numpy_helper

    node, extra = act
    names = []
    for i, value in enumerate(extra):
        names.append(f"{prefix}_in{i}")
        inits.append(numpy_helper.from_array(np.asarray(value), names[-1]))
    copy = helper.make_node(node.op_type, [x, *names], [y], name=f"{prefix}_{node.op_type}")
    copy.attribute.extend(node.attribute)
    return [copy]


def head_cells(xy: np.ndarray, stride: int, hs: int, ws: int, kernel: int, blur: bool = False
               ) -> tuple[np.ndarray, ...]:
    """The cells bilinear sampling at level pixels ``xy (n, 2)`` reads and what the head needs for them.

    Returns ``cells (S,)`` flat indices (row-major, into the ``hs x ws`` map) of the cells the head runs on,
    ``inputs (U,)`` flat indices of the cells whose expanded features the depthwise kernel reads,
    ``taps (k*k, S)``: for tap j of cell i, the row of ``inputs`` it reads, or U outside the map,
    ``corners (4, n)``: the rows of the K sampled cells of each point's four bilinear corners (00, 01, 10,
    11), the weights ``fu, fv (n,)`` of :func:`~astrofeat.extract.detect.bilinear_cells`, and ``btaps``:
    None, or with ``blur`` ``(9, K)`` the rows of ``cells`` of each sampled cell's 3x3 neighbours (row-major,
    clamped at the edges, as an edge-replicating pad) while ``cells`` are those neighbourhoods' S cells.
    """
    from astrofeat.extract.sampling import bilinear_cells

    u0, v0, u1, v1, fu, fv = bilinear_cells(xy, stride, hs, ws)
    corner_cells = np.stack([v0 * ws + u0, v0 * ws + u1, v1 * ws + u0, v1 * ws + u1])  # (4, n)
    targets, corners = np.unique(corner_cells, return_inverse=True)
    cells, inputs, taps, btaps = cell_plan(targets, hs, ws, kernel, blur)
    return cells, inputs, taps, corners.reshape(corner_cells.shape), fu, fv, btaps


def cell_plan(targets: np.ndarray, hs: int, ws: int, kernel: int, blur: bool = False) -> tuple[np.ndarray, ...]:
    """What the cell graph needs to return the head's map at ``targets (K,)``, sorted unique flat cell indices
    of an ``hs x ws`` map, in that order: ``cells (S,)`` the cells the head runs on (the targets, or with
    ``blur`` their clamped 3x3 neighbourhoods), ``inputs (U,)`` and ``taps (k*k, S)`` as in :func:`head_cells`,
    and ``btaps (9, K)`` (with ``blur``, else None)."""
    cells, btaps = targets, None
    if blur:
        by, bx = np.divmod(targets, ws)
        dy, dx = np.divmod(np.arange(9), 3)
        near = (np.clip(by[None, :] + dy[:, None] - 1, 0, hs - 1) * ws
                + np.clip(bx[None, :] + dx[:, None] - 1, 0, ws - 1))  # (9, K)
        cells, btaps = np.unique(near, return_inverse=True)
        btaps = btaps.reshape(near.shape)
    cy, cx = np.divmod(cells, ws)
    r = kernel // 2
    dy, dx = np.divmod(np.arange(kernel * kernel), kernel)
    ny, nx = cy[None, :] + dy[:, None] - r, cx[None, :] + dx[:, None] - r  # (k*k, S)
    inside = (ny >= 0) & (ny < hs) & (nx >= 0) & (nx < ws)
    flat = np.where(inside, ny * ws + nx, hs * ws)  # hs*ws: outside the map
    mark = np.zeros(hs * ws, bool)
    mark[flat[inside]] = True
    inputs = np.flatnonzero(mark)
    in_row = np.full(hs * ws + 1, len(inputs), np.int64)
    in_row[inputs] = np.arange(len(inputs))
    return cells, inputs, in_row[flat], btaps
