"""What a run ran on: the CPU, its fast bf16 units, torch, the thread count and the kernels.

Training under the same seed and thread count is bit-identical on one CPU kind, not across
kinds: oneDNN picks its bf16 kernels by instruction set (AMX, AVX512-BF16, AVX512, AVX2) and
each rounds and sums in its own order (README, Reproducibility).  Every run records these facts
beside its key (``run.json``); :func:`kernel_fingerprint` tells whether two machines compute the
model's operations to the same bits.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

import torch

BF16_FLAGS = ("amx_bf16", "avx512_bf16")
"""/proc/cpuinfo flags of the CPU units that make bf16 autocast fast."""


@lru_cache(maxsize=2)
def cpu_info(path: str = "/proc/cpuinfo") -> tuple[str, frozenset[str]]:
    """(model name, flags) of the first CPU in ``path`` (Linux x86); ("", {}) where unreadable."""
    try:
        text = Path(path).read_text(errors="ignore")
    except OSError:
        return "", frozenset()
    model, flags = "", frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = value.strip()
        elif key == "flags" and not flags:
            flags = frozenset(value.split())
        if model and flags:
            break
    return model, flags


def kernel_fingerprint() -> dict[str, str]:
    """The first 12 hex digits of the sha256 of seeded CPU operations' outputs, by operation:
    ``bf16_matmul``, ``bf16_conv`` (under bf16 autocast, as training runs), ``fp32_matmul``,
    ``fp32_conv``, at the models' sizes (~0.1 s in a fresh process, mostly oneDNN's first
    compile).  Equal digests and thread counts: the machines compute these operations to the
    same bits; a differing one: weights trained on them will differ."""
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(256, 512, generator=gen), torch.randn(512, 192, generator=gen)
    x, w = torch.randn(8, 32, 32, 32, generator=gen), torch.randn(48, 32, 3, 3, generator=gen)

    def ops():
        return {"matmul": a @ b, "conv": torch.nn.functional.conv2d(x, w, padding=1)}

    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = ops()
        full = ops()
    outputs = {**{f"bf16_{k}": v for k, v in low.items()}, **{f"fp32_{k}": v for k, v in full.items()}}
    return {k: hashlib.sha256(v.float().contiguous().numpy().tobytes()).hexdigest()[:12] for k, v in outputs.items()}


def machine_facts() -> dict:
    """``{"cpu", "bf16_units", "cpu_capability", "torch", "threads", "kernels"}``: the CPU's model
    name, which of :data:`BF16_FLAGS` it has, the vector instruction set torch dispatches to,
    torch's version, its intra-op thread count and :func:`kernel_fingerprint`."""
    model, flags = cpu_info()
    return {"cpu": model, "bf16_units": [f for f in BF16_FLAGS if f in flags],
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "kernels": kernel_fingerprint()}
