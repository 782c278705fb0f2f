"""A tiny localizer run (fresh seeded weights in the checkpoint-pointer layout) for the
policy trainers' tests: training one would cost more than the tests themselves."""

from __future__ import annotations

import dataclasses
import socket
from pathlib import Path

import pytest
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.models.checkpoint import checkpoint_dir, save_localizer
from activegeo.models.localizer import build_localizer
from activegeo.models.tokenizer import WordTokenizer
from activegeo.train.common import publish_checkpoint

TINY_LOCALIZER = {"d": 16, "heads": 2, "ffn": 32, "num_queries": 4, "decoder_layers": 1,
                  "cnn_widths": [8, 8, 16], "cnn_extra_blocks": 0}


@pytest.fixture(scope="session")
def tiny_localizer(tiny_dataset, tmp_path_factory) -> Path:
    """Run folder of a freshly built tiny localizer (seed 0) sized for ``tiny_dataset``."""
    train = GeoDataset(tiny_dataset, "train")
    tok = WordTokenizer.build(t.text for t in train.targets if t.text)
    scene = train.scenes[0]
    torch.manual_seed(0)
    loc = build_localizer(**TINY_LOCALIZER, vocab_size=tok.vocab_size, uav_px=train.uav_size(scene)[0],
                          sat_px=int(train.load_satellite(scene).shape[1]))
    run = tmp_path_factory.mktemp("localizer") / "loc"
    save_localizer(checkpoint_dir(run, 0), loc, tok)
    publish_checkpoint(run, 0, done=True)
    return run


@pytest.fixture(scope="session")
def oracle_run(tiny_dataset, tiny_localizer, tmp_path_factory) -> Path:
    """Oracle trajectories of the tiny train split (3 chunks of 32 episodes)."""
    from activegeo.train.oracle import preset, run_oracle

    out = tmp_path_factory.mktemp("oracle") / "oracle"
    run_oracle(dataclasses.replace(preset("tiny"), localizer=str(tiny_localizer), data=str(tiny_dataset), out=str(out)),
               progress=False)
    return out


@pytest.fixture(scope="session")
def sft_run(tiny_dataset, tiny_localizer, oracle_run, tmp_path_factory) -> Path:
    """A tiny SFT run (4 epochs) on ``oracle_run``."""
    from activegeo.train.sft import preset, train_sft

    out = tmp_path_factory.mktemp("sft") / "sft"
    train_sft(dataclasses.replace(preset("tiny"), oracle=str(oracle_run), localizer=str(tiny_localizer), data=str(tiny_dataset),
                                  out=str(out), epochs=4), progress=False)
    return out


@pytest.fixture
def master_port() -> int:
    """A TCP port free on this machine now, for torchrun's rendezvous (a fixed one collides
    with another test run on the same machine)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
