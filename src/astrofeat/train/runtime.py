"""Where and how a run computes: device, bf16 autocast, hardware description, per-step seeds."""
from __future__ import annotations

import hashlib
import platform
from pathlib import Path

import torch


def cpu_has_bf16_matmul() -> bool:
    """True when the CPU has bf16 matrix units (AMX-BF16 or AVX512-BF16) that oneDNN can use."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def use_bf16(setting: str, device: torch.device) -> bool:
    """Resolve ``runtime.bf16`` ('auto', 'on', 'off') for ``device``."""
    if setting == "off":
        return False
    if setting == "on":
        return True
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return cpu_has_bf16_matmul()


def hardware_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA)"
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {torch.get_num_threads()} threads"


def step_seed(seed: int, rank: int, step: int) -> int:
    """Seed of one step's loss sampling (64-bit, from a hash so neighbouring steps are unrelated)."""
    h = hashlib.blake2b(f"{seed}/{rank}/{step}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & ((1 << 63) - 1)
