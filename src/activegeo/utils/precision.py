"""Mixed precision: one ``--precision fp32|bf16|auto`` setting for every trainer and ``eval``.

``auto`` is bf16 autocast where the hardware has fast bf16 matrix units (a CPU with AMX or
AVX512-BF16, a CUDA device that supports bf16), fp16 autocast with a gradient scaler on
an older CUDA device, and fp32 elsewhere.  Only the model's forward runs under autocast;
losses, softmax-based heat maps of the losses, IoUs, rewards and the policy maths take the
outputs cast back to fp32 (see :func:`to_fp32`).
"""

from __future__ import annotations

import contextlib

import torch

from activegeo.utils.errors import UserError
from activegeo.utils.machine import BF16_FLAGS, cpu_info

PRECISIONS = ("auto", "fp32", "bf16", "fp16")


def cpu_has_fast_bf16() -> bool:
    """True when /proc/cpuinfo lists ``amx_bf16`` or ``avx512_bf16`` (Linux x86)."""
    return bool(cpu_info()[1] & set(BF16_FLAGS))


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """``auto|fp32|bf16|fp16`` on ``device`` -> the concrete ``fp32``, ``bf16`` or ``fp16``."""
    if precision not in PRECISIONS:
        raise UserError(f"--precision must be one of {', '.join(PRECISIONS)} (got {precision!r})")
    device = torch.device(device)
    if precision == "fp16" and device.type != "cuda":
        raise UserError("--precision fp16 needs a CUDA device (use bf16 or fp32 on the CPU)")
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "bf16" if device.type == "cpu" and cpu_has_fast_bf16() else "fp32"


def autocast(precision: str, device: str | torch.device = "cpu"):
    """A context manager running the forward in ``precision`` (already resolved)."""
    device = torch.device(device)
    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


def grad_scaler(precision: str, device: str | torch.device = "cpu"):
    """A ``torch.amp.GradScaler`` for fp16 (enabled only there; bf16 and fp32 need none)."""
    device = torch.device(device)
    return torch.amp.GradScaler(device.type, enabled=precision == "fp16")


def to_fp32(obj):
    """Floating tensors inside dicts / lists / tuples cast to float32 (others unchanged)."""
    if isinstance(obj, torch.Tensor):
        return obj.float() if obj.is_floating_point() else obj
    if isinstance(obj, dict):
        return {k: to_fp32(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_fp32(v) for v in obj)
    return obj
