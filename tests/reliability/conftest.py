"""Fixtures and checks shared by the reliability tests.

``rel_localizer`` / ``rel_oracle`` / ``rel_sft`` are a short real training chain on the
``tiny_dataset`` (2 localizer steps, the tiny oracle, 1 SFT epoch): enough for the policy
trainers to start from, built once per session.  ``assert_no_partial_files`` is what a
reader would find after a kill: every file under its final name decodes, and anything
incomplete sits under a dot-prefixed ``.*.tmp`` name.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from activegeo.data.dataset import GeoDataset
from activegeo.data.pixel_store import PixelStore
from activegeo.models.checkpoint import latest_checkpoint, read_checkpoint
from activegeo.utils.io import sha256_file

# the hand-written dataset writer of the reader tests
sys.path.insert(0, str(Path(__file__).parents[1] / "data"))

TINY_MODEL = {"d": 16, "heads": 2, "ffn": 32, "num_queries": 4, "decoder_layers": 1,
              "cnn_widths": [8, 8, 16], "cnn_extra_blocks": 0, "uav_px": 32, "sat_px": 48}


@pytest.fixture(scope="session")
def rel_localizer(tiny_dataset, tmp_path_factory) -> Path:
    """A localizer run of 2 real training steps on ``tiny_dataset``."""
    from activegeo.train.localizer import LocalizerTrainConfig, train_localizer

    out = tmp_path_factory.mktemp("rel") / "loc"
    cfg = LocalizerTrainConfig(data=str(tiny_dataset), out=str(out), steps=2, batch_size=4, warmup=1,
                               checkpoint_every=2, log_every=1, model=dict(TINY_MODEL))
    return train_localizer(cfg, progress=False)


@pytest.fixture(scope="session")
def rel_oracle(tiny_dataset, rel_localizer, tmp_path_factory) -> Path:
    from activegeo.train.oracle import preset, run_oracle

    out = tmp_path_factory.mktemp("rel") / "oracle"
    run_oracle(dataclasses.replace(preset("tiny"), localizer=str(rel_localizer), data=str(tiny_dataset), out=str(out)),
               progress=False)
    return out


@pytest.fixture(scope="session")
def rel_sft(tiny_dataset, rel_localizer, rel_oracle, tmp_path_factory) -> Path:
    from activegeo.train.sft import preset, train_sft

    out = tmp_path_factory.mktemp("rel") / "sft"
    return train_sft(dataclasses.replace(preset("tiny"), oracle=str(rel_oracle), localizer=str(rel_localizer), data=str(tiny_dataset),
                                  out=str(out), epochs=1), progress=False)


@pytest.fixture(scope="session")
def digests():
    """:func:`tree_digests`, for the test modules."""
    return tree_digests


@pytest.fixture(scope="session")
def no_partial_files():
    """:func:`assert_no_partial_files`, for the test modules."""
    return assert_no_partial_files


def tree_digests(root: Path, skip: tuple[str, ...] = ()) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root`` (top-level folders in ``skip`` left out)."""
    return {p.relative_to(root).as_posix(): sha256_file(p) for p in sorted(root.rglob("*"))
            if p.is_file() and p.relative_to(root).parts[0] not in skip}


def _decodes(path: Path) -> None:
    """Raise unless ``path`` decodes as what its name says."""
    suffix = path.suffix
    if suffix == ".json":
        json.loads(path.read_text(encoding="utf-8"))
    elif suffix == ".jsonl":
        for line in path.read_text(encoding="utf-8").splitlines():
            json.loads(line)
    elif suffix == ".png":
        with Image.open(path) as im:
            im.load()
    elif suffix == ".safetensors":
        load_file(str(path))
    elif suffix == ".pt":
        torch.load(path, map_location="cpu", weights_only=True)
    elif suffix == ".rgb":  # a decoded-pixel store's entry: its header and its length agree
        if PixelStore(path.parent.parent).get(path.stem) is None:
            raise ValueError("not a whole pixel-store entry")
    else:
        raise AssertionError(f"unexpected file type {path}")


def assert_no_partial_files(root: Path) -> int:
    """Check what a reader finds under ``root`` after a kill; returns the files checked.

    Temp files must be dot-prefixed ``.*.tmp``; TensorBoard's own event logs (``tb/``) are
    not ours to check; every other file decodes by its suffix, the checkpoint a run's
    ``latest.json`` names (and its ``best/``) loads, and a manifest only exists beside a
    complete dataset whose every checksum matches.
    """
    checked = 0
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if not path.is_file() or "tb" in rel.parts:
            continue
        if path.name.startswith(".") and path.name.endswith(".tmp"):
            continue
        assert not path.name.endswith(".tmp"), f"temp file under a reader's name: {rel}"
        try:
            _decodes(path)
        except AssertionError:
            raise
        except Exception as exc:
            raise AssertionError(f"partial or undecodable file {rel}: {type(exc).__name__}: {exc}") from None
        checked += 1
    for pointer in root.rglob("latest.json"):
        folder, _ = latest_checkpoint(pointer.parent)
        kind = json.loads((folder / "config.json").read_text())["kind"]
        read_checkpoint(folder, kind)
        torch.load(folder / "train_state.pt", map_location="cpu", weights_only=True)
        if (pointer.parent / "best").is_dir():
            read_checkpoint(pointer.parent / "best", "policy")
    manifest = root / "manifest.json"
    if manifest.is_file():
        for rel, digest in json.loads(manifest.read_text())["checksums"].items():
            assert sha256_file(root / rel) == digest, f"manifest lists a changed file {rel}"
        for split in json.loads(manifest.read_text())["splits"]:
            GeoDataset(root, split)
    return checked
