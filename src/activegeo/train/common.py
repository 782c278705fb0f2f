"""What every trainer shares: distributed setup, schedules, training-state checkpoints,
logging and the non-finite-loss guard.

Trainers run unchanged as plain ``python`` and under ``torchrun --nproc_per_node=N``
(DDP; gloo on CPU, nccl on GPU); rank 0 logs and saves.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pickle
import random
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from activegeo.data.layout import dataset_fingerprint
from activegeo.models.checkpoint import (
    CONFIG,
    CONFIG_FILE,
    LATEST_FILE,
    checkpoint_dir,
    latest_checkpoint,
    model_dir,
)
from activegeo.policy.checkpoint import BEST_DIR
from activegeo.utils.config import (
    NOT_KEYED,
    describe_difference,
    jsonable,
    path_kind,
    settings_key,
    without_unset,
)
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_path, atomic_write_json, read_json, sha256_file
from activegeo.utils.machine import machine_facts
from activegeo.utils.precision import resolve_precision

STATE_FILE = "train_state.pt"
RUN_FILE = "run.json"
TRAJECTORIES = "trajectories.safetensors"


@dataclass
class DistContext:
    """Where this process sits in a (possibly single-process) job."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def all_reduce_mean(self, value: torch.Tensor) -> torch.Tensor:
        if not self.distributed:
            return value
        value = value.detach().clone()
        dist.all_reduce(value, op=dist.ReduceOp.SUM)
        return value / self.world_size

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def average_gradients(self, params: list[torch.nn.Parameter]) -> None:
        """All-reduce the mean gradient over ranks in one flat buffer (no-op single-process).

        The one gradient sync of every trainer: it works for any method of a module (GRPO
        re-scores through ``ActionPolicy.evaluate``, not ``forward``).  A parameter without a
        gradient on every rank (e.g. Attn_mv in stage single) keeps ``grad = None``, so
        AdamW skips it exactly as in a single process.
        """
        if not self.distributed or not params:
            return
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        used = torch.tensor([p.grad is not None for p in params], dtype=grads[0].dtype, device=grads[0].device)
        flat = torch.cat([g.reshape(-1) for g in grads] + [used])
        dist.all_reduce(flat)
        flat[: -len(params)] /= self.world_size
        offset = 0
        for p, n_used in zip(params, flat[-len(params):].tolist(), strict=True):
            n = p.numel()
            p.grad = flat[offset:offset + n].view_as(p).clone() if n_used > 0 else None
            offset += n


def init_distributed(device: str = "auto") -> DistContext:
    """Initialise from torchrun's environment variables; single process when absent."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() and device in ("auto", "cuda")
    dev = torch.device("cuda", local) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return DistContext(rank=rank, world_size=world, device=dev)


def shutdown_distributed() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def warmup_cosine(optimizer: torch.optim.Optimizer, warmup: int, total: int, min_ratio: float = 0.05):
    """Linear warm-up for ``warmup`` steps, then cosine decay to ``min_ratio`` x lr at ``total``."""

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(1, warmup)
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def rng_state() -> dict[str, Any]:
    """Python, NumPy and torch RNG states in a form ``torch.load(weights_only=True)`` accepts."""
    np_state = np.random.get_state()
    return {
        "python": json.dumps(random.getstate()),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "gauss": [int(np_state[3]), float(np_state[4])]},
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    py = json.loads(state["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))
    np_s = state["numpy"]
    np.random.set_state(("MT19937", np_s["keys"].numpy().astype(np.uint32), np_s["pos"],
                         np_s["gauss"][0], np_s["gauss"][1]))
    torch.set_rng_state(state["torch"])


def save_training_state(ckpt_dir: Path, step: int, optimizer, scheduler, extra: dict | None = None) -> None:
    """Optimizer, scheduler, RNG and step, atomically (weights are saved separately as safetensors)."""
    payload = {"step": step, "optimizer": optimizer.state_dict(), "rng": rng_state(),
               "scheduler": scheduler.state_dict() if scheduler is not None else None,
               "extra": extra or {}}
    with atomic_path(Path(ckpt_dir) / STATE_FILE) as tmp:
        torch.save(payload, tmp)


def load_training_state(ckpt_dir: Path, optimizer, scheduler) -> tuple[int, dict]:
    """Restore what :func:`save_training_state` wrote; returns (step, extra)."""
    path = Path(ckpt_dir) / STATE_FILE
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        optimizer.load_state_dict(payload["optimizer"])
        if scheduler is not None and payload["scheduler"] is not None:
            scheduler.load_state_dict(payload["scheduler"])
    except FileNotFoundError:
        raise UserError("no training state to resume from", path) from None
    except pickle.UnpicklingError:  # weights_only=True met something that is not plain tensors
        raise UserError("training state holds objects other than tensors; refused to unpickle it "
                        "(torch.load weights_only=True)", path) from None
    except Exception as exc:  # truncated or foreign file: one line, not a traceback
        first = (str(exc).strip().splitlines() or [""])[0]
        raise UserError(f"cannot read training state ({type(exc).__name__}: {first})", path) from None
    set_rng_state(payload["rng"])
    return int(payload["step"]), payload["extra"]


# --- run keys ------------------------------------------------------------------------------
class StaleRun(UserError):
    """A run folder made with other settings than the ones asked for."""


def served_identity(meta: dict) -> str:
    """A checkpoint's identity from its ``config.json`` contents: the weights' sha256, plus the
    localizer's answer rule when it has one (runs without one keep the identity they had)."""
    overlap = meta.get("config", {}).get("answer_overlap")
    sha = str(meta["weights_sha256"])
    return sha if overlap is None else f"{sha}+answer_overlap={overlap}"


def input_identity(path: str | Path) -> str:
    """What a run reads at ``path``, by content: the sha256 of the weights a run serves (its
    ``best`` policy, else its newest checkpoint; with a localizer's answer rule, which changes
    every episode's answer but no weight, ``+answer_overlap=X`` after it), of an oracle run's
    trajectories, or the fingerprint of a dataset."""
    path = Path(path)
    if not path.exists():
        raise UserError("does not exist", path)
    if (path / BEST_DIR / CONFIG).is_file():
        return served_identity(read_json(path / BEST_DIR / CONFIG))
    if (path / LATEST_FILE).is_file():
        return served_identity(read_json(model_dir(path) / CONFIG))
    if (path / TRAJECTORIES).is_file():
        return sha256_file(path / TRAJECTORIES)
    return dataset_fingerprint(path)


def run_key(cfg) -> dict:
    """``{"key", "settings"}`` of a run: its settings dataclass without the output folder, the
    fields of :data:`~activegeo.utils.config.NOT_KEYED` and those of ``KEYED_WHEN_SET`` at their
    default, every input path replaced by :func:`input_identity` of what it holds."""
    settings = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name in NOT_KEYED or path_kind(f) == "output":
            continue
        if f.name == "precision":  # what the run computes in: auto resolves by the hardware
            value = resolve_precision(value, "cuda" if torch.cuda.is_available() else "cpu")
        if f.name == "model" and value.get("reid_encoder"):  # a run the model is built from
            value = {**value, "reid_encoder": input_identity(value["reid_encoder"])}
        settings[f.name] = input_identity(value) if path_kind(f) == "input" and value else value
    return settings_key(without_unset(settings))


def check_run_key(run_dir: Path, key: dict) -> None:
    """Refuse to continue a run folder made with other settings (one line naming the first
    difference); an empty or absent folder is fine."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir() or not any(run_dir.iterdir()):
        return
    path = run_dir / RUN_FILE
    stored = read_json(path) if path.is_file() else None
    if stored is None or stored.get("key") != key["key"]:
        why = describe_difference(stored.get("settings") if stored else None, key["settings"])
        raise StaleRun(f"run folder was made with other settings ({why}); pick another --out", run_dir)


def save_run(run_dir: Path, cfg, key: dict, **facts) -> None:
    """``train_config.json`` (the settings dataclass as it is) and ``run.json`` (its key plus
    ``facts`` the run resolved, e.g. ``world_size`` or the built model's settings, and the
    ``machine`` it ran on, :func:`~activegeo.utils.machine.machine_facts`)."""
    atomic_write_json(Path(run_dir) / CONFIG_FILE, jsonable(cfg))
    atomic_write_json(Path(run_dir) / RUN_FILE, jsonable({**key, **facts, "machine": machine_facts()}))


def publish_checkpoint(run_dir: Path, step: int, done: bool = False) -> None:
    """Point ``latest.json`` at the complete checkpoint folder of ``step`` and drop older ones.

    A checkpoint folder is written whole before this pointer moves (one atomic rename), so a
    kill at any moment leaves the previous checkpoint usable.
    """
    run_dir = Path(run_dir)
    atomic_write_json(run_dir / LATEST_FILE, {"step": step, "dir": checkpoint_dir(run_dir, step).name,
                                              "done": done})
    for old in run_dir.glob("ckpt-*"):
        if old.name != checkpoint_dir(run_dir, step).name:
            shutil.rmtree(old, ignore_errors=True)


def check_finite(loss: torch.Tensor, step: int, run_dir: Path) -> None:
    """Stop training on a NaN/inf loss, naming the step; the last good checkpoint stays."""
    if not torch.isfinite(loss).all():
        raise UserError(f"loss became {loss.item()} at step {step}; training stopped, "
                        f"the last good checkpoint is kept", run_dir)


def start_or_resume(run_dir: Path, resume: bool) -> tuple[Path, dict] | None:
    """(folder, pointer) of the checkpoint to resume from, None to start fresh; a run folder
    that already holds a checkpoint is never overwritten without ``resume``."""
    found = latest_checkpoint(run_dir) if Path(run_dir).is_dir() else None
    if found is not None and not resume:
        raise UserError("run folder already holds a checkpoint; pass --resume or pick another --out", run_dir)
    return found


def is_finished(found: tuple[Path, dict] | None) -> bool:
    """Whether :func:`start_or_resume`'s checkpoint is a run's final one."""
    return found is not None and bool(found[1].get("done"))


def optimizer_step(loss: torch.Tensor, params: list[torch.nn.Parameter], opt, sched, grad_clip: float,
                   ctx: DistContext, step: int, run_dir: Path) -> torch.Tensor:
    """The one update of every trainer: finite check, backward, gradient mean over ranks,
    clipping, optimizer and scheduler step.  Returns the gradient norm before clipping."""
    check_finite(loss, step, run_dir)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    ctx.average_gradients(params)
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    opt.step()
    sched.step()
    return grad_norm


@contextmanager
def training_loop(run_dir: Path, ctx: DistContext, start: int, total: int, desc: str, progress: bool):
    """``with training_loop(...) as (steps, logger)``: the progress bar over ``start..total``
    (rank 0 only) and the scalar logger of a run, closed on the way out."""
    logger = ScalarLogger(run_dir, enabled=ctx.is_main)
    bar = tqdm(range(start, total), initial=start, total=total, desc=desc,
               disable=not (progress and ctx.is_main), dynamic_ncols=True)
    try:
        yield bar, logger
    finally:
        logger.close()


def log_step(logger, bar, ctx, sched, terms: dict, grad_norm, step: int, start: int, t0: float,
             charts: dict | None = None) -> None:
    """Log one optimizer step's losses (mean over ranks), lr, grad norm, steps/s since
    ``start`` (at wall time ``t0``) and ``charts`` (name -> float, the same on every rank);
    show the loss on the progress bar."""
    scalars = {f"losses/{k}": ctx.all_reduce_mean(v.detach()).item() for k, v in terms.items()}
    scalars |= {"charts/lr": sched.get_last_lr()[0], "charts/grad_norm": float(grad_norm),
                "charts/steps_per_s": (step + 1 - start) / max(1e-9, time.time() - t0)}
    scalars |= {f"charts/{k}": v for k, v in (charts or {}).items()}
    logger.log(step + 1, scalars)
    bar.set_postfix(loss=f"{scalars['losses/loss']:.3f}")


class ScalarLogger:
    """Namespaced scalars (``losses/...``, ``charts/...``) to TensorBoard and a JSONL file.

    Only rank 0 writes.  TensorBoard is optional at run time: without it, JSONL only.
    """

    def __init__(self, run_dir: Path, enabled: bool = True):
        self.enabled = enabled
        self.path = Path(run_dir) / "log.jsonl"
        self.tb = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(Path(run_dir) / "tb"))
            except ImportError:
                self.tb = None

    def log(self, step: int, scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        row = {"step": step, **{k: float(v) for k, v in scalars.items()}}
        with open(self.path, "a", encoding="utf-8") as f:  # append-only log; not read back
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(k, float(v), step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
