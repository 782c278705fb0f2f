"""What a run ran on: the CPU, its fast bf16 units, torch and the thread count.

Training under the same seed and thread count is bit-identical on one CPU kind, not across
kinds: oneDNN picks its bf16 kernels by instruction set (AMX, AVX512-BF16, AVX512, AVX2) and
each sums in its own order (README, Reproducibility).  Every run records these facts beside its
key (``run.json``), so two runs that differ can be told apart by the machine.
"""

from __future__ import annotations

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


def machine_facts() -> dict:
    """``{"cpu", "bf16_units", "cpu_capability", "torch", "threads"}``: the CPU's model name, which
    of :data:`BF16_FLAGS` it has, the vector instruction set torch dispatches to, torch's
    version and its intra-op thread count."""
    model, flags = cpu_info()
    return {"cpu": model, "bf16_units": [f for f in BF16_FLAGS if f in flags],
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
            "threads": torch.get_num_threads()}
