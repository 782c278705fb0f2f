"""Kill and resume: SIGKILL ``data build`` and the trainers at seeded random moments, resume,
and require the uninterrupted run's bytes / weights; after every kill no partial file sits
under a reader's name.

The commands run as ``activegeo.cli.main.main(argv)`` in processes forked from one "zygote"
that imported torch and the CLI once: a fresh ``python -m activegeo.cli.main`` spends
seconds importing torch, and the kills have to land in the work, not in the import.  Each
child is its own process group (the data build's pool workers die with it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import selectors
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import activegeo
from activegeo.models.checkpoint import latest_checkpoint
from activegeo.utils.errors import UserError

pytestmark = pytest.mark.faults

KILLS = 5  # landed kills per command
MAX_TRIES = 12

ZYGOTE = r"""
import json, os, sys
import torch
torch.set_num_threads(1)
import activegeo.cli.main as cli
out = os.fdopen(1, "w", buffering=1)
out.write("ready\n")
for line in sys.stdin:
    argv, log = json.loads(line)
    pid = os.fork()
    if pid == 0:
        os.setsid()
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        code = 1
        try:
            code = cli.main(argv)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    out.write(f"{pid}\n")
    _, status = os.waitpid(pid, 0)
    out.write(f"signal {os.WTERMSIG(status)}\n" if os.WIFSIGNALED(status) else f"exit {os.WEXITSTATUS(status)}\n")
"""


class Zygote:
    """Runs CLI commands in forked children; ``run(argv, kill_after)`` -> (status, seconds)."""

    def __init__(self, logs: Path):
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(activegeo.__file__).parents[1])}
        self.proc = subprocess.Popen([sys.executable, "-c", ZYGOTE], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env, bufsize=0)
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.proc.stdout, selectors.EVENT_READ)
        self.logs, self.count = logs, 0
        assert self._line(120) == "ready"

    def _line(self, timeout: float) -> str:
        buf, deadline = b"", time.monotonic() + timeout
        while not buf.endswith(b"\n"):
            if not self.sel.select(max(0.0, deadline - time.monotonic())):
                raise AssertionError(f"zygote silent for {timeout} s")
            chunk = self.proc.stdout.read(1)
            assert chunk, "zygote died"
            buf += chunk
        return buf.decode().strip()

    def run(self, argv: list[str], kill_after: float | None = None, timeout: float = 300) -> tuple[str, float]:
        self.count += 1
        log = self.logs / f"run-{self.count:03d}.log"
        self.proc.stdin.write((json.dumps([argv, str(log)]) + "\n").encode())
        t0 = time.monotonic()
        pid = int(self._line(30))
        if kill_after is not None:
            time.sleep(max(0.0, kill_after - (time.monotonic() - t0)))
            with contextlib.suppress(ProcessLookupError):  # already finished: a no-op kill
                os.killpg(pid, signal.SIGKILL)
        status = self._line(timeout)
        if status not in ("exit 0", "signal 9"):
            raise AssertionError(f"{argv} -> {status}:\n{log.read_text()[-3000:]}")
        return status, time.monotonic() - t0

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    z = Zygote(tmp_path_factory.mktemp("zygote-logs"))
    yield z
    z.close()


def kill_and_resume(zygote: Zygote, argv_for, out: Path, seed: int, check) -> dict:
    """Run ``argv_for(ref)`` uninterrupted, then ``argv_for(out)`` killed at seeded random moments
    inside the measured duration (restarting from scratch when a run outlives its kill), then
    to completion.  Returns {"ref", "kills", "tries", "seconds"}."""
    ref = out.with_name(out.name + "-ref")
    _, duration = zygote.run(argv_for(ref))
    rng = np.random.default_rng(seed)
    kills = tries = 0
    while kills < KILLS:
        tries += 1
        assert tries <= MAX_TRIES, f"only {kills} of {tries} kills landed inside the run"
        status, _ = zygote.run(argv_for(out), kill_after=float(rng.uniform(0.1, 0.6)) * duration)
        if status == "signal 9":
            kills += 1
            check(out)
        else:  # it finished first: start again so that the next kills land in the work
            shutil.rmtree(out)
    zygote.run(argv_for(out))
    check(out)
    print(f"\n{' '.join(argv_for(out)[:2])}: {kills} kills landed in {tries} tries; one run {duration:.1f} s")
    return {"ref": ref, "kills": kills, "tries": tries, "seconds": duration}


def assert_same_weights(a: Path, b: Path) -> int:
    """Every safetensors file of run ``a`` has the same tensors in run ``b``; returns the count."""
    files = sorted(p.relative_to(a) for p in a.rglob("*.safetensors"))
    assert files == sorted(p.relative_to(b) for p in b.rglob("*.safetensors"))
    for rel in files:
        x, y = load_file(str(a / rel)), load_file(str(b / rel))
        assert x.keys() == y.keys(), rel
        for k in x:
            assert torch.equal(x[k], y[k]), f"{rel}: {k}"
    return len(files)


def test_data_build_survives_kills(zygote, tiny_dataset, tmp_path, no_partial_files, digests):
    res = kill_and_resume(zygote, lambda out: ["data", "build", "--preset", "tiny", "--out", str(out),
                                               "--workers", "2"], tmp_path / "tiny", seed=1, check=no_partial_files)
    # .build holds the builder's per-scene records (its documented bookkeeping)
    got = digests(tmp_path / "tiny", skip=(".build",))
    assert got == digests(res["ref"], skip=(".build",))
    assert got == digests(tiny_dataset, skip=(".build",))
    assert len(got) > 500 and res["kills"] >= KILLS


def test_localizer_training_survives_kills(zygote, tiny_dataset, tmp_path, no_partial_files):
    res = kill_and_resume(zygote, lambda out: [
        "train", "localizer", "--preset", "tiny", "--data", str(tiny_dataset), "--out", str(out),
        "--steps", "4", "--checkpoint-every", "1", "--batch-size", "4", "--model", "d=16",
        "--model", "ffn=32", "--resume", "--no-progress"], tmp_path / "loc", seed=2, check=no_partial_files)
    assert assert_same_weights(res["ref"], tmp_path / "loc") == 1
    assert json.loads((tmp_path / "loc" / "latest.json").read_text())["done"]


def test_sft_training_survives_kills(zygote, tiny_dataset, rel_localizer, rel_oracle, tmp_path, no_partial_files):
    res = kill_and_resume(zygote, lambda out: [
        "train", "sft", "--preset", "tiny", "--data", str(tiny_dataset), "--localizer", str(rel_localizer),
        "--oracle", str(rel_oracle), "--out", str(out), "--epochs", "3", "--resume", "--no-progress"],
        tmp_path / "sft", seed=3, check=no_partial_files)
    assert assert_same_weights(res["ref"], tmp_path / "sft") == 2  # last checkpoint + best
    assert (json.loads((tmp_path / "sft" / "metrics.json").read_text())
            == json.loads((res["ref"] / "metrics.json").read_text()))


def test_grpo_training_survives_kills(zygote, tiny_dataset, rel_localizer, rel_sft, tmp_path, no_partial_files):
    res = kill_and_resume(zygote, lambda out: [
        "train", "grpo", "--preset", "tiny", "--data", str(tiny_dataset), "--localizer", str(rel_localizer),
        "--sft", str(rel_sft), "--out", str(out), "--max-episodes", "6", "--val-every", "1",
        "--val-max-episodes", "4", "--resume", "--no-progress"], tmp_path / "grpo", seed=4, check=no_partial_files)
    assert assert_same_weights(res["ref"], tmp_path / "grpo") == 2
    assert (json.loads((tmp_path / "grpo" / "metrics.json").read_text())
            == json.loads((res["ref"] / "metrics.json").read_text()))


def _poison_after(real, calls: int, value: float):
    """``real`` whose loss (first return value) becomes ``value`` from call ``calls + 1`` on."""
    def wrapped(*args, **kwargs):
        wrapped.n += 1
        loss, *rest = real(*args, **kwargs)
        return (loss + value if wrapped.n > calls else loss, *rest)
    wrapped.n = 0
    return wrapped


def test_inf_sft_loss_stops_and_keeps_the_last_good_checkpoint(tiny_dataset, rel_localizer, rel_oracle,
                                                               tmp_path, monkeypatch, no_partial_files):
    value = float("inf")
    from activegeo.train import sft as sft_mod

    per_epoch = -(-json.loads((rel_oracle / "trajectories.json").read_text())["decisions"] // 32)
    monkeypatch.setattr(sft_mod, "sft_loss", _poison_after(sft_mod.sft_loss, per_epoch, value))
    run = tmp_path / "sft"
    cfg = dataclasses.replace(sft_mod.preset("tiny"), oracle=str(rel_oracle), localizer=str(rel_localizer), data=str(tiny_dataset),
                            out=str(run))
    with pytest.raises(UserError, match=rf"sft: loss became {value} at step {per_epoch}; training stopped"):
        sft_mod.train_sft(cfg, progress=False)
    assert latest_checkpoint(run)[1] == {"step": 1, "dir": "ckpt-0000001", "done": False}
    no_partial_files(run)  # and the kept checkpoint + best/ load


def test_nan_grpo_loss_stops_and_keeps_the_last_good_checkpoint(tiny_dataset, rel_localizer, rel_sft,
                                                                tmp_path, monkeypatch, no_partial_files):
    value = float("nan")
    from activegeo.train import grpo as grpo_mod

    monkeypatch.setattr(grpo_mod, "grpo_loss", _poison_after(grpo_mod.grpo_loss, 4, value))  # 4 passes = iteration 0
    run = tmp_path / "grpo"
    cfg = dataclasses.replace(grpo_mod.preset("tiny"), sft=str(rel_sft), localizer=str(rel_localizer), data=str(tiny_dataset), out=str(run), **{"max_episodes": 6, "val_every": 1,
                                 "val_max_episodes": 4, "update_passes": 4})
    with pytest.raises(UserError, match=rf"grpo: loss became {value} at step 4; training stopped"):
        grpo_mod.train_grpo(cfg, progress=False)
    assert latest_checkpoint(run)[1] == {"step": 1, "dir": "ckpt-0000001", "done": False}
    no_partial_files(run)


def test_crash_while_replacing_best_leaves_a_loadable_best(tiny_dataset, rel_localizer, rel_oracle, tmp_path,
                                                           monkeypatch, no_partial_files):
    """``best/`` is rewritten in place when a later epoch wins; a kill between its new weights
    and its new config.json must not leave a folder whose checksum fails."""
    from activegeo.models import checkpoint
    from activegeo.policy.policy import ActionPolicy
    from activegeo.train import sft as sft_mod

    real = checkpoint.atomic_write_json

    def die_on_second_best_config(path, obj):
        if Path(path).name == "config.json" and "best" in Path(path).parent.name:
            die_on_second_best_config.n += 1
            if die_on_second_best_config.n == 2:
                raise KeyboardInterrupt  # stands in for SIGKILL at this exact point
        real(path, obj)

    die_on_second_best_config.n = 0
    monkeypatch.setattr(checkpoint, "atomic_write_json", die_on_second_best_config)
    monkeypatch.setattr(sft_mod, "best_entry", lambda history: history[-1])  # every epoch replaces best/
    run = tmp_path / "sft"
    cfg = dataclasses.replace(sft_mod.preset("tiny"), oracle=str(rel_oracle), localizer=str(rel_localizer), data=str(tiny_dataset),
                            out=str(run))
    with pytest.raises(KeyboardInterrupt):
        sft_mod.train_sft(cfg, progress=False)
    ActionPolicy.load(run / "best")  # the epoch-1 policy, whole
    no_partial_files(run)
