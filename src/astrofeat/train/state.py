"""Resumable trainer state: one safetensors file, no pickles.

``trainer_state.safetensors`` holds every tensor a resumed run needs — the network's and the loss's
parameters and buffers, Adam's moments — and, in its header
metadata, one JSON document with the step, counters, optimiser hyperparameters and the resolved
config. One file, written atomically, so weights and optimiser state can never come from two
different steps. ``trainer_state.json`` beside it is a readable copy of the JSON part (not read back).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from astrofeat.config import config_differences, to_dict
from astrofeat.io import atomic_write_bytes, atomic_write_text, canonical_safetensors

STATE_FILE = "trainer_state.safetensors"
STATE_JSON = "trainer_state.json"
FORMAT = "astrofeat-trainer-state"
FORMAT_VERSION = 1
#: config keys that may differ between a run and its resumption (they do not change the numbers)
RESUMABLE_CHANGES = ("train.steps", "train.val_every", "train.checkpoint_every", "train.keep_every", "train.log_every",
                     "train.max_nonfinite", "runtime.", "data.workers", "name")


def _flatten(prefix: str, obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """Move every tensor of a nested dict/list into ``tensors`` (key ``prefix.path``); return the
    JSON-able skeleton with ``{"__tensor__": key}`` in their place."""
    if isinstance(obj, torch.Tensor):
        tensors[prefix] = obj.detach().to("cpu").contiguous().clone()
        return {"__tensor__": prefix}
    if isinstance(obj, dict):
        return {"__dict__": [[_key(k), _flatten(f"{prefix}.{k}", v, tensors)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        return [_flatten(f"{prefix}.{i}", v, tensors) for i, v in enumerate(obj)]
    if isinstance(obj, float) and not np.isfinite(obj):
        return {"__float__": repr(obj)}
    return obj


def _key(k: Any) -> Any:
    if isinstance(k, (int, str)):
        return k
    raise TypeError(f"trainer state: unsupported dict key {k!r}")


def _unflatten(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__float__" in obj:
            return float(obj["__float__"])
        return {k: _unflatten(v, tensors) for k, v in obj["__dict__"]}
    if isinstance(obj, list):
        return [_unflatten(v, tensors) for v in obj]
    return obj


def save_trainer_state(directory: str | Path, doc: dict, tensors: dict[str, Any]) -> Path:
    """Write ``directory/trainer_state.safetensors``: the nested ``tensors`` mapping (state dicts,
    RNG states) flattened into named tensors, ``doc`` (JSON-able) and the skeleton in its metadata."""
    from safetensors.torch import save as st_save

    flat: dict[str, torch.Tensor] = {}
    skeleton = _flatten("s", tensors, flat)
    header = {"format": FORMAT, "format_version": FORMAT_VERSION, "doc": doc, "skeleton": skeleton}
    directory = Path(directory)
    path = atomic_write_bytes(directory / STATE_FILE,
                              canonical_safetensors(st_save(flat, metadata={"astrofeat": json.dumps(header)})))
    atomic_write_text(directory / STATE_JSON, json.dumps(doc, indent=2, default=str) + "\n")
    return path


def load_trainer_state(directory: str | Path) -> tuple[dict, dict]:
    """``(doc, tensors)`` as given to :func:`save_trainer_state`; raises ``ValueError`` naming the file."""
    from safetensors import SafetensorError, safe_open

    path = Path(directory) / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no trainer state to resume from")
    try:
        flat = {}
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            for k in f.keys():
                flat[k] = f.get_tensor(k)
        header = json.loads(meta["astrofeat"])
    except (SafetensorError, OSError, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable trainer state ({e})") from None
    if header.get("format") != FORMAT or header.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format {header.get('format')!r} v{header.get('format_version')!r}, "
                         f"expected {FORMAT!r} v{FORMAT_VERSION}")
    return header["doc"], _unflatten(header["skeleton"], flat)


def _added_at_default(saved: dict, cfg, key: str) -> bool:
    """True when ``key`` (dotted) is absent from the saved config and ``cfg`` holds its dataclass default:
    a setting added to the program after the run was saved, which the run therefore ran with."""
    import dataclasses

    parts = key.split(".")
    node = saved
    for part in parts[:-1]:
        node = node.get(part) if isinstance(node, dict) else None
        if node is None:
            return False
    if not isinstance(node, dict) or parts[-1] in node:
        return False
    parent = cfg
    for part in parts[:-1]:
        parent = getattr(parent, part, None)
    if parent is None or not dataclasses.is_dataclass(parent):
        return False
    field = next((f for f in dataclasses.fields(parent) if f.name == parts[-1]), None)
    if field is None:
        return False
    if field.default is not dataclasses.MISSING:
        default = field.default
    elif field.default_factory is not dataclasses.MISSING:
        default = field.default_factory()
    else:
        return False
    return getattr(parent, parts[-1]) == default


def check_resumable(doc: dict, path: Path, cfg, teacher_sha256: str | None, world_size: int,
                    reference_sha256: str | None = None) -> None:
    """Raise ``ValueError`` naming ``path`` unless the saved state ``doc`` may be resumed with config
    ``cfg`` (equal up to :data:`RESUMABLE_CHANGES`), the same teacher weights, the same weights of a DISK
    anchor's start network (``train.init``; a shipped name can move on) and the same world size."""
    now = json.loads(json.dumps(to_dict(cfg), default=str))  # as saved: tuples become lists
    diffs = [k for k in config_differences(doc["config"], now)
             if not any(k == p or (p.endswith(".") and k.startswith(p)) for p in RESUMABLE_CHANGES)
             and not _added_at_default(doc["config"], cfg, k)]
    if diffs:
        raise ValueError(f"{path}: the run was made with a different config ({', '.join(diffs)}); "
                         f"resume with the same config (or start a new --out)")
    saved = doc.get("teacher_sha256")  # absent in states written before it was recorded
    if saved and teacher_sha256 and saved != teacher_sha256:
        raise ValueError(f"{path}: the teacher {cfg.distill.teacher} now has other weights than the run "
                         f"was distilled from (sha256 {teacher_sha256[:12]}... vs {saved[:12]}...); "
                         "restore that teacher or start a new --out")
    saved = doc.get("reference_sha256")
    if saved and reference_sha256 and saved != reference_sha256:
        raise ValueError(f"{path}: train.init {cfg.train.init} now has other weights than the run's detection "
                         f"anchor started from (sha256 {reference_sha256[:12]}... vs {saved[:12]}...); restore "
                         "those weights or start a new --out")
    if doc["world_size"] != world_size:
        raise ValueError(f"{path}: saved with world size {doc['world_size']}, resuming with {world_size}")
